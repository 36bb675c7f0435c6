//! NumPy `.npy` files: reading format versions 1–3 and writing version 1, C order,
//! little-endian, in the dtypes the scene layout and the command line use; and the two typed
//! arrays the queries take (points, reference descriptors).

use std::path::Path;

use super::{write_atomic, FileError};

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
    pub fn read(path: &Path) -> Result<Self, FileError> {
        let bytes = std::fs::read(path).map_err(|e| FileError::io(path, e))?;
        Self::parse(bytes).map_err(|problem| FileError::format(path, problem))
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
pub fn read_points(path: &Path) -> Result<Vec<glam::Vec3>, FileError> {
    let a = NpyArray::read(path)?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(FileError::format(path, format!("points must have shape (N, 3), found {:?}", a.shape)));
    }
    if !matches!(a.dtype, DType::F32 | DType::F64) {
        return Err(FileError::format(path, format!("points must be float32 or float64, found {:?}", a.dtype)));
    }
    let points: Vec<glam::Vec3> = a.to_f32().chunks_exact(3).map(glam::Vec3::from_slice).collect();
    if let Some(i) = points.iter().position(|p| !p.is_finite()) {
        return Err(FileError::format(path, format!("point {i} is {} (not finite)", points[i])));
    }
    Ok(points)
}

/// Reference descriptors for a similarity query from a `.npy` file: `(K, C)` (or `(C,)`, one
/// reference) float32. Returns the row-major values and K.
pub fn read_references(path: &Path) -> Result<(Vec<f32>, usize), FileError> {
    let a = NpyArray::read(path)?;
    if !matches!(a.dtype, DType::F32) {
        return Err(FileError::format(path, format!("references must be float32, found {:?}", a.dtype)));
    }
    let k = match a.shape.as_slice() {
        [_] => 1,
        [k, _] => *k,
        s => return Err(FileError::format(path, format!("references must have shape (K, C), found {s:?}"))),
    };
    Ok((a.to_f32(), k))
}

/// Element types that can be written to `.npy`.
pub trait NpyElement: Copy {
    /// Its dtype.
    const DTYPE: DType;
    /// Appends its little-endian bytes.
    fn put(self, out: &mut Vec<u8>);
}

impl NpyElement for f32 {
    const DTYPE: DType = DType::F32;
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElement for half::f16 {
    const DTYPE: DType = DType::F16;
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElement for u8 {
    const DTYPE: DType = DType::U8;
    fn put(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

impl NpyElement for bool {
    const DTYPE: DType = DType::Bool;
    fn put(self, out: &mut Vec<u8>) {
        out.push(self as u8);
    }
}

/// An array whose shape does not hold exactly its data.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("shape {shape:?} does not hold the {values} values given")]
pub struct ShapeError {
    /// The shape.
    pub shape: Vec<usize>,
    /// The values given.
    pub values: usize,
}

/// Encodes `data` with `shape` as a version 1 `.npy` file; an error when the shape does not
/// hold exactly the data.
pub fn encode<T: NpyElement>(shape: &[usize], data: &[T]) -> Result<Vec<u8>, ShapeError> {
    let cells = shape.iter().try_fold(1usize, |a, &n| a.checked_mul(n));
    if cells != Some(data.len()) {
        return Err(ShapeError { shape: shape.to_vec(), values: data.len() });
    }
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape_text = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", T::DTYPE.descr(), shape_text);
    // Pad so that the data starts on a 64-byte boundary, the header ending in '\n'.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * T::DTYPE.size());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in data {
        v.put(&mut out);
    }
    Ok(out)
}

/// Writes `data` with `shape` to `path`, whole or not at all.
pub fn write<T: NpyElement>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), FileError> {
    let bytes = encode(shape, data).map_err(|problem| FileError::format(path, problem.to_string()))?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_f32() {
        let data = [1.0f32, -2.5, 3.25, 0.0, 7.0, 8.0];
        let arr = NpyArray::parse(encode(&[2, 3], &data).unwrap()).unwrap();
        assert_eq!(arr.shape, vec![2, 3]);
        assert_eq!(arr.dtype, DType::F32);
        assert_eq!(arr.to_f32(), data);
        let one = NpyArray::parse(encode(&[3], &[1u8, 2, 3]).unwrap()).unwrap();
        assert_eq!(one.shape, vec![3]);
        assert_eq!(one.to_f32(), vec![1.0, 2.0, 3.0]);
        assert!(encode(&[2, 2], &data).is_err());
    }

    #[test]
    fn rejects_truncated_and_foreign() {
        let mut bytes = encode(&[4], &[1.0f32, 2.0, 3.0, 4.0]).unwrap();
        bytes.truncate(bytes.len() - 4);
        assert!(NpyArray::parse(bytes).unwrap_err().contains("needs 16"));
        assert!(NpyArray::parse(b"PK\x03\x04 not npy".to_vec()).is_err());
        let mut bytes = encode(&[1], &[1.0f32]).unwrap();
        let at = bytes.windows(3).position(|w| w == b"<f4").unwrap();
        bytes[at + 1] = b'i';
        assert!(NpyArray::parse(bytes).unwrap_err().contains("not supported"));
    }
}
