//! Writing NumPy `.npy` files (format version 1, C order, little-endian); reading is
//! `scene::npy`.

use std::path::Path;

use super::write_atomic;
use super::WriteError;
use crate::scene::npy::DType;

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
pub fn write<T: NpyElement>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), WriteError> {
    let bytes = encode(shape, data).map_err(|problem| WriteError::content(path, problem.to_string()))?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::npy::NpyArray;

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
