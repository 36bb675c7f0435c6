//! A small reader for NumPy `.npy` files (format versions 1–3, C order, little-endian): the
//! dtypes the scene layout and the command line use. Writing is `output::npy`.

use std::path::Path;

use super::SceneError;

/// The element types this reader understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// `<f2`
    F16,
    /// `<f4`
    F32,
    /// `<f8`
    F64,
    /// `|u1`
    U8,
    /// `|b1`
    Bool,
}

impl DType {
    fn parse(descr: &str) -> Option<Self> {
        Some(match descr {
            "<f2" => Self::F16,
            "<f4" => Self::F32,
            "<f8" => Self::F64,
            "|u1" | "<u1" => Self::U8,
            "|b1" => Self::Bool,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F16 => 2,
            Self::F32 => 4,
            Self::F64 => 8,
            Self::U8 | Self::Bool => 1,
        }
    }

    /// The `descr` string of the header.
    pub fn descr(self) -> &'static str {
        match self {
            Self::F16 => "<f2",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
            Self::U8 => "|u1",
            Self::Bool => "|b1",
        }
    }
}

/// An array read from a `.npy` file, its values widened to `f64`.
#[derive(Debug, Clone)]
pub struct NpyArray {
    /// The shape, outermost first.
    pub shape: Vec<usize>,
    /// The element type in the file.
    pub dtype: DType,
    bytes: Vec<u8>,
}

impl NpyArray {
    /// Reads and parses a `.npy` file.
    pub fn read(path: &Path) -> Result<Self, SceneError> {
        let bytes = std::fs::read(path).map_err(|e| SceneError::io(path, e))?;
        Self::parse(bytes).map_err(|problem| SceneError::format(path, problem))
    }

    pub(crate) fn parse(mut bytes: Vec<u8>) -> Result<Self, String> {
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return Err("not a .npy file (bad magic)".into());
        }
        let major = bytes[6];
        let (header_len, start) = match major {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
            _ => return Err(format!("unsupported .npy version {major}")),
        };
        let header = bytes.get(start..start + header_len).ok_or("truncated .npy header")?;
        let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
        let field = |key: &str| -> Result<&str, String> {
            let at = header.find(&format!("'{key}'")).ok_or(format!("header has no '{key}'"))?;
            let rest = &header[at + key.len() + 2..];
            let colon = rest.find(':').ok_or("malformed header")?;
            Ok(rest[colon + 1..].trim_start())
        };
        let descr = field("descr")?;
        let descr = descr.trim_start_matches(['\'', '"']);
        let descr = &descr[..descr.find(['\'', '"']).ok_or("malformed descr")?];
        let dtype = DType::parse(descr)
            .ok_or(format!("dtype '{descr}' is not supported (expected float16, float32, float64, uint8 or bool)"))?;
        if field("fortran_order")?.starts_with("True") {
            return Err("Fortran-ordered arrays are not supported; save with C order".into());
        }
        let shape_text = field("shape")?;
        let shape_text = shape_text.strip_prefix('(').ok_or("malformed shape")?;
        let shape_text = &shape_text[..shape_text.find(')').ok_or("malformed shape")?];
        let shape = shape_text
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.trim_end_matches('L').parse::<usize>().map_err(|_| format!("bad shape entry '{s}'")))
            .collect::<Result<Vec<_>, _>>()?;
        let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or("shape overflows")?;
        let data_len = count.checked_mul(dtype.size()).ok_or("shape overflows")?;
        let data_start = start + header_len;
        if bytes.len() - data_start < data_len {
            return Err(format!(
                "file holds {} data bytes but shape {:?} of {} needs {}",
                bytes.len() - data_start,
                shape,
                descr,
                data_len
            ));
        }
        bytes.drain(..data_start);
        bytes.truncate(data_len);
        Ok(Self { shape, dtype, bytes })
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as `f32` (float64 is rounded, booleans are 0 or 1).
    pub fn to_f32(&self) -> Vec<f32> {
        let b = &self.bytes;
        match self.dtype {
            DType::F16 => b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            DType::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            DType::F64 => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
            DType::U8 | DType::Bool => b.iter().map(|&v| v as f32).collect(),
        }
    }

    /// The values as `f64`.
    pub fn to_f64(&self) -> Vec<f64> {
        match self.dtype {
            DType::F64 => self.bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
            _ => self.to_f32().into_iter().map(f64::from).collect(),
        }
    }
}

/// Query points from a `.npy` file: shape `(N, 3)`, float32 or float64, every point finite;
/// anything else is an error naming the file.
pub fn read_points(path: &Path) -> Result<Vec<glam::Vec3>, SceneError> {
    let a = NpyArray::read(path)?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(SceneError::format(path, format!("points must have shape (N, 3), found {:?}", a.shape)));
    }
    if !matches!(a.dtype, DType::F32 | DType::F64) {
        return Err(SceneError::format(path, format!("points must be float32 or float64, found {:?}", a.dtype)));
    }
    let points: Vec<glam::Vec3> = a.to_f32().chunks_exact(3).map(glam::Vec3::from_slice).collect();
    if let Some(i) = points.iter().position(|p| !p.is_finite()) {
        return Err(SceneError::format(path, format!("point {i} is {} (not finite)", points[i])));
    }
    Ok(points)
}

/// Reference descriptors for a similarity query from a `.npy` file: `(K, C)` (or `(C,)`, one
/// reference) float32. Returns the row-major values and K.
pub fn read_references(path: &Path) -> Result<(Vec<f32>, usize), SceneError> {
    let a = NpyArray::read(path)?;
    if !matches!(a.dtype, DType::F32) {
        return Err(SceneError::format(path, format!("references must be float32, found {:?}", a.dtype)));
    }
    let k = match a.shape.as_slice() {
        [_] => 1,
        [k, _] => *k,
        s => return Err(SceneError::format(path, format!("references must have shape (K, C), found {s:?}"))),
    };
    Ok((a.to_f32(), k))
}
