//! A reader of `safetensors` files (the format PyTorch users save weights in): an 8-byte
//! little-endian header length, a JSON header naming each tensor's dtype, shape and byte range,
//! then the raw data. Float32 tensors are read as they are, float16 and bfloat16 ones widened
//! to float32; every size and range is checked against the file before anything is allocated.

use std::collections::BTreeMap;
use std::path::Path;

use super::FileError;

/// Largest header accepted (bytes): a model's header is a few kilobytes.
pub const MAX_HEADER: u64 = 1 << 20;

/// A float32 tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub values: Vec<f32>,
}

#[derive(serde::Deserialize)]
struct Entry {
    dtype: String,
    shape: Vec<u64>,
    data_offsets: [u64; 2],
}

/// The tensors of a safetensors file's content; `source` names it in errors.
pub fn read(bytes: &[u8], source: &str) -> Result<BTreeMap<String, Tensor>, FileError> {
    Ok(read_with_metadata(bytes, source)?.0)
}

/// A file's string metadata (`__metadata__`).
pub type Metadata = BTreeMap<String, String>;

/// The tensors and the string metadata (empty when absent) of a safetensors file's content.
pub fn read_with_metadata(bytes: &[u8], source: &str) -> Result<(BTreeMap<String, Tensor>, Metadata), FileError> {
    let bad = |problem: String| FileError::format(Path::new(source), problem);
    if bytes.len() < 8 {
        return Err(bad(format!("{} bytes: a safetensors file starts with an 8-byte header length", bytes.len())));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap_or([0; 8]));
    if n > MAX_HEADER || n > (bytes.len() - 8) as u64 {
        return Err(bad(format!("header length {n} is past the file ({} bytes) or above {MAX_HEADER}", bytes.len())));
    }
    let header = &bytes[8..8 + n as usize];
    let data = &bytes[8 + n as usize..];
    let raw: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| bad(format!("header: {e}")))?;
    let mut out = BTreeMap::new();
    let mut metadata = BTreeMap::new();
    for (name, value) in raw {
        if name == "__metadata__" {
            metadata = serde_json::from_value(value).map_err(|e| bad(format!("__metadata__: {e}")))?;
            continue;
        }
        let e: Entry = serde_json::from_value(value).map_err(|e| bad(format!("tensor '{name}': {e}")))?;
        let width = match e.dtype.as_str() {
            "F32" => 4,
            "F16" | "BF16" => 2,
            other => return Err(bad(format!("tensor '{name}' is {other}; F32, F16 and BF16 are read"))),
        };
        let [start, end] = e.data_offsets;
        let count = e.shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d));
        let ok = start <= end
            && end <= data.len() as u64
            && count.and_then(|c| c.checked_mul(width)) == Some(end - start)
            && e.shape.iter().all(|&d| d <= usize::MAX as u64);
        if !ok {
            return Err(bad(format!(
                "tensor '{name}': shape {:?} and byte range {start}..{end} disagree or leave the {} data bytes",
                e.shape,
                data.len()
            )));
        }
        let bytes = &data[start as usize..end as usize];
        let values = match e.dtype.as_str() {
            "F32" => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            "F16" => bytes.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            _ => bytes.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        };
        out.insert(name, Tensor { shape: e.shape.iter().map(|&d| d as usize).collect(), values });
    }
    Ok((out, metadata))
}

/// Encodes float32 tensors as a safetensors file (what [`read`] reads; tests and tools).
pub fn write(tensors: &BTreeMap<String, Tensor>) -> Vec<u8> {
    write_with_metadata(tensors, &BTreeMap::new())
}

/// [`write()`] with string metadata (`__metadata__`, left out when empty).
pub fn write_with_metadata(tensors: &BTreeMap<String, Tensor>, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::json!(metadata));
    }
    let mut data = Vec::new();
    for (name, t) in tensors {
        let start = data.len();
        data.extend(t.values.iter().flat_map(|v| v.to_le_bytes()));
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut h = serde_json::Value::Object(header).to_string().into_bytes();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend(data);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let mut t = BTreeMap::new();
        t.insert("w".to_string(), Tensor { shape: vec![2, 3], values: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0] });
        t.insert("b".to_string(), Tensor { shape: vec![2], values: vec![-1.0, 0.5] });
        let bytes = write(&t);
        assert_eq!(read(&bytes, "x").unwrap(), t);
        for cut in [0, 7, 8, 20, bytes.len() - 1] {
            assert!(read(&bytes[..cut], "x").is_err(), "cut {cut}");
        }
        let mut huge = bytes.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(read(&huge, "x").unwrap_err().to_string().contains("header length"));
        let meta = BTreeMap::from([("num_heads".to_string(), "6".to_string())]);
        let (back, m) = read_with_metadata(&write_with_metadata(&t, &meta), "x").unwrap();
        assert_eq!((back, m), (t, meta));
    }

    #[test]
    fn half_precision_tensors_are_widened() {
        let vals = [1.5f32, -2.25, 0.0];
        let mut data: Vec<u8> = vals.iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect();
        data.extend(vals.iter().flat_map(|&v| half::bf16::from_f32(v).to_le_bytes()));
        let h = r#"{"a":{"dtype":"F16","shape":[3],"data_offsets":[0,6]},"b":{"dtype":"BF16","shape":[3],"data_offsets":[6,12]}}"#;
        let mut bytes = (h.len() as u64).to_le_bytes().to_vec();
        bytes.extend(h.as_bytes());
        bytes.extend(data);
        let t = read(&bytes, "x").unwrap();
        assert_eq!(t["a"].values, vals);
        assert_eq!(t["b"].values, vals);
    }
}
