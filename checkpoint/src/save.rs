//! Writing safetensors files: f32 tensors as F32 or BF16, or tensors kept in their own dtype.

use crate::weights::{Dtype, WeightError};
use std::collections::HashMap;
use std::path::Path;

/// Writes f32 tensors to a safetensors file (F32, or BF16 rounded to nearest even).
pub fn save_safetensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    bf16: bool,
    metadata: Option<HashMap<String, String>>,
) -> Result<(), WeightError> {
    save_safetensors_as(path, tensors, |_| bf16, metadata)
}

/// [`save_safetensors`] with the dtype chosen per tensor: BF16 where `bf16(name)`, else F32.
pub fn save_safetensors_as(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    bf16: impl Fn(&str) -> bool,
    metadata: Option<HashMap<String, String>>,
) -> Result<(), WeightError> {
    let raw: Vec<(String, RawTensor<'static>)> = tensors
        .iter()
        .map(|(name, shape, values)| {
            let (dtype, bytes): (Dtype, Vec<u8>) = if bf16(name) {
                let bytes = values
                    .iter()
                    .flat_map(|v| half::bf16::from_f32(*v).to_bits().to_le_bytes())
                    .collect();
                (Dtype::BF16, bytes)
            } else {
                (
                    Dtype::F32,
                    values.iter().flat_map(|v| v.to_le_bytes()).collect(),
                )
            };
            let t = RawTensor {
                dtype,
                shape: shape.clone(),
                bytes: std::borrow::Cow::Owned(bytes),
            };
            (name.clone(), t)
        })
        .collect();
    save_raw(path, &raw, metadata)
}

/// One tensor to write as it is: its dtype, shape and row-major little-endian bytes.
pub struct RawTensor<'a> {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: std::borrow::Cow<'a, [u8]>,
}

impl safetensors::View for &RawTensor<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
            .to_safetensors()
            .unwrap_or(safetensors::Dtype::U8)
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// Writes tensors to a safetensors file keeping each one's dtype (a BF16 tensor stays BF16).
pub fn save_raw(
    path: &Path,
    tensors: &[(String, RawTensor<'_>)],
    metadata: Option<HashMap<String, String>>,
) -> Result<(), WeightError> {
    if let Some((name, t)) = tensors
        .iter()
        .find(|(_, t)| t.dtype.to_safetensors().is_none())
    {
        return Err(WeightError::Invalid {
            detail: format!(
                "tensor {name:?} has dtype {}, which safetensors cannot hold",
                t.dtype
            ),
        });
    }
    safetensors::serialize_to_file(tensors.iter().map(|(n, t)| (n.as_str(), t)), metadata, path)
        .map_err(|e| WeightError::Io {
            path: path.to_path_buf(),
            detail: format!("{e:?}"),
        })
}
