//! `.pt` / `.pth` files as `torch.save` writes them, read without Python and without executing
//! anything: a zip archive ([`zip`]) holding `<name>/data.pkl` (the object, a pickle: [`pickle`])
//! and `<name>/data/<key>` (each storage's raw little-endian bytes).
//!
//! No crate does this in the project's terms: `serde-pickle` has no persistent ids (the storages)
//! and no refusal of globals, candle's reader comes with candle. The reader is these three files;
//! `tests/tests/fuzz.rs` feeds it 10 000 mutated archives and pickles a run.

pub mod pickle;
pub mod write;
pub mod zip;

use crate::weights::Dtype;
pub use pickle::{PickleError, TensorRef, Value};
pub use zip::ZipError;

/// Parsing a torch file ([`parse`]) failed. The variants keep the zip or pickle error as their
/// source and name the entry or tensor they concern.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TorchError {
    /// The file starts with a pickle: a torch file from before 1.6, which was not a zip archive.
    #[error("a legacy (pre-1.6, non-zip) torch file: re-save it with a current torch.save")]
    Legacy,
    /// The file starts with neither a zip signature nor a pickle.
    #[error("not a torch zip archive (no PK signature)")]
    NotZip,
    /// The zip container is truncated, corrupt or compressed.
    #[error(transparent)]
    Zip(#[from] ZipError),
    /// The archive does not hold exactly one top-level `<name>/data.pkl`.
    #[error("expected one <name>/data.pkl in the archive, found {found}")]
    DataPkl { found: usize },
    /// The archive's `<name>/byteorder` is not `little`.
    #[error("storages saved {order:?}-endian; only little-endian files are read")]
    ByteOrder { order: String },
    /// The archive's pickle (`entry`, `<name>/data.pkl`) is malformed or names a refused global.
    #[error("{entry}: {source}")]
    Pickle {
        entry: String,
        #[source]
        source: PickleError,
    },
    /// The pickle's object holds more than [`MAX_TENSORS`] tensors and dicts.
    #[error("more than {MAX_TENSORS} tensors and dicts (containers shared into a huge tree)")]
    TooManyTensors,
    /// The tensor `name` (its dotted path in the object) cannot be placed in the archive.
    #[error("tensor {name:?}: {source}")]
    Tensor {
        name: String,
        #[source]
        source: TensorError,
    },
}

/// A tensor's view does not fit its storage in the archive. Each variant names the storage's
/// entry or the view's numbers.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TensorError {
    /// The storage's entry `<name>/data/<key>` is not in the archive.
    #[error("its storage {entry} is missing from the archive")]
    MissingStorage { entry: String },
    /// The storage's element type is one this reader does not size (`Dtype::Other`).
    #[error("its storage {entry} has dtype {dtype}")]
    UnsupportedDtype { entry: String, dtype: Dtype },
    /// A storage's element count that does not fit this machine's `usize`.
    #[error("a huge storage ({numel} elements)")]
    HugeStorage { numel: u64 },
    /// The storage's entry holds fewer bytes than its element count needs.
    #[error("its storage {entry} holds {bytes} bytes, fewer than {numel} elements of {element_bytes} bytes")]
    StorageTooSmall {
        entry: String,
        bytes: usize,
        numel: usize,
        element_bytes: usize,
    },
    /// The product of the shape overflows `usize`.
    #[error("a shape {shape:?} whose size overflows")]
    ShapeOverflow { shape: Vec<usize> },
    /// A view offset that does not fit this machine's `usize`.
    #[error("a huge offset ({offset})")]
    HugeOffset { offset: u64 },
    /// The last element the view reaches overflows `usize`.
    #[error("strides that overflow (offset {offset}, shape {shape:?}, strides {strides:?})")]
    StrideOverflow {
        offset: usize,
        shape: Vec<usize>,
        strides: Vec<usize>,
    },
    /// The view reaches elements past the end of its storage.
    #[error("the view (offset {offset}, shape {shape:?}, strides {strides:?}) reaches past its storage of {numel} elements")]
    ViewPastStorage {
        offset: usize,
        shape: Vec<usize>,
        strides: Vec<usize>,
        numel: usize,
    },
}

/// Where a tensor's elements lie in the archive.
#[derive(Debug, Clone, PartialEq)]
pub enum Placement {
    /// Row-major in one run of bytes (as `state_dict`s are).
    Contiguous(std::ops::Range<usize>),
    /// A strided view: the storage's bytes, the view's offset and strides in elements.
    Strided {
        storage: std::ops::Range<usize>,
        offset: usize,
        strides: Vec<usize>,
    },
}

/// One tensor of a torch file.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchTensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub placement: Placement,
}

impl TorchTensor {
    /// The tensor's bytes, row-major: borrowed from `archive` when contiguous, else gathered.
    pub fn bytes<'a>(&self, archive: &'a [u8]) -> std::borrow::Cow<'a, [u8]> {
        let (storage, offset, strides) = match &self.placement {
            Placement::Contiguous(r) => return std::borrow::Cow::Borrowed(&archive[r.clone()]),
            Placement::Strided {
                storage,
                offset,
                strides,
            } => (storage, *offset, strides),
        };
        let es = self.dtype.size().unwrap_or(1);
        let data = &archive[storage.clone()];
        let n: usize = self.shape.iter().product();
        let mut out = Vec::with_capacity(n * es);
        let mut index = vec![0usize; self.shape.len()];
        for _ in 0..n {
            let e = offset + index.iter().zip(strides).map(|(i, s)| i * s).sum::<usize>();
            out.extend_from_slice(&data[e * es..(e + 1) * es]);
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < self.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        std::borrow::Cow::Owned(out)
    }
}

/// Most tensors one file may name (the Wan2.2 DiT has 825, a Fast-WAM checkpoint with its
/// optimizer a few thousand); a pickle that shares containers into more is refused.
pub const MAX_TENSORS: usize = 1_000_000;

/// A parsed torch file: its object and its tensors, flattened to dotted names.
#[derive(Debug)]
pub struct TorchFile {
    /// The archive's top-level name (`<name>/data.pkl`).
    pub prefix: String,
    pub root: Value,
    pub tensors: Vec<(String, TorchTensor)>,
}

/// The entries of a top-level `model_options` dict of strings and booleans, as
/// `("model_options.<key>", value)` (none when the file has no such dict).
pub fn model_options(root: &Value) -> Vec<(String, String)> {
    let Value::Dict(d) = root else {
        return Vec::new();
    };
    let options = d.items.iter().find_map(|(k, v)| match (k, v) {
        (Value::Str(k), Value::Dict(o)) if &**k == "model_options" => Some(o),
        _ => None,
    });
    let Some(options) = options else {
        return Vec::new();
    };
    options
        .items
        .iter()
        .filter_map(|(k, v)| {
            let Value::Str(k) = k else { return None };
            let v = match v {
                Value::Str(s) => s.to_string(),
                Value::Bool(b) => b.to_string(),
                Value::Int(i) => i.to_string(),
                _ => return None,
            };
            Some((format!("model_options.{k}"), v))
        })
        .collect()
}

/// Parses a torch zip archive held in `b` (usually a memory map). Tensors inside nested dicts
/// (string or int keys) are named by their dotted path (`mot.mixtures.video.blocks.0.ffn.0.weight`);
/// lists and tuples are skipped (an optimizer's `param_groups`).
pub fn parse(b: &[u8]) -> Result<TorchFile, TorchError> {
    if !b.starts_with(b"PK") {
        return Err(if b.starts_with(&[0x80]) {
            TorchError::Legacy
        } else {
            TorchError::NotZip
        });
    }
    let entries = zip::entries(b)?;
    let pkl: Vec<&String> = entries
        .keys()
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let [pkl] = pkl[..] else {
        return Err(TorchError::DataPkl { found: pkl.len() });
    };
    let prefix = pkl.trim_end_matches("/data.pkl").to_string();
    if let Some(e) = entries.get(&format!("{prefix}/byteorder")) {
        let order = &b[e.start..e.start + e.len];
        if order != b"little" {
            return Err(TorchError::ByteOrder {
                order: String::from_utf8_lossy(order).into_owned(),
            });
        }
    }
    let e = entries[pkl];
    let root = pickle::load(&b[e.start..e.start + e.len]).map_err(|source| TorchError::Pickle {
        entry: pkl.clone(),
        source,
    })?;
    let mut tensors = Vec::new();
    let mut stack: Vec<(String, &Value)> = vec![(String::new(), &root)];
    let mut visited = 0usize;
    while let Some((path, v)) = stack.pop() {
        visited += 1;
        if visited > MAX_TENSORS {
            return Err(TorchError::TooManyTensors);
        }
        match v {
            Value::Dict(d) => {
                for (k, v) in d.items.iter().rev() {
                    let key = match k {
                        Value::Str(s) => s.to_string(),
                        Value::Int(i) => i.to_string(),
                        _ => continue,
                    };
                    let name = if path.is_empty() {
                        key
                    } else {
                        format!("{path}.{key}")
                    };
                    stack.push((name, v));
                }
            }
            Value::Tensor(t) => match locate(&entries, &prefix, t) {
                Ok(t) => tensors.push((path, t)),
                Err(source) => return Err(TorchError::Tensor { name: path, source }),
            },
            _ => {}
        }
    }
    Ok(TorchFile {
        prefix,
        root,
        tensors,
    })
}

fn locate(
    entries: &std::collections::HashMap<String, zip::Entry>,
    prefix: &str,
    t: &TensorRef,
) -> Result<TorchTensor, TensorError> {
    let key = format!("{prefix}/data/{}", t.storage.key);
    let Some(e) = entries.get(&key) else {
        return Err(TensorError::MissingStorage { entry: key });
    };
    let Some(es) = t.storage.dtype.size() else {
        return Err(TensorError::UnsupportedDtype {
            entry: key,
            dtype: t.storage.dtype.clone(),
        });
    };
    let numel = usize::try_from(t.storage.numel).map_err(|_| TensorError::HugeStorage {
        numel: t.storage.numel,
    })?;
    if numel.checked_mul(es).is_none_or(|n| n > e.len) {
        return Err(TensorError::StorageTooSmall {
            entry: key,
            bytes: e.len,
            numel,
            element_bytes: es,
        });
    }
    let n = t
        .shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| TensorError::ShapeOverflow {
            shape: t.shape.clone(),
        })?;
    let offset =
        usize::try_from(t.offset).map_err(|_| TensorError::HugeOffset { offset: t.offset })?;
    let tensor = |placement| TorchTensor {
        dtype: t.storage.dtype.clone(),
        shape: t.shape.clone(),
        placement,
    };
    if n == 0 {
        return Ok(tensor(Placement::Contiguous(e.start..e.start)));
    }
    // The last element the view reaches must lie inside the storage.
    let extent = t
        .shape
        .iter()
        .zip(&t.strides)
        .try_fold(offset, |a, (&d, &s)| {
            (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))
        })
        .ok_or_else(|| TensorError::StrideOverflow {
            offset,
            shape: t.shape.clone(),
            strides: t.strides.clone(),
        })?;
    if extent >= numel {
        return Err(TensorError::ViewPastStorage {
            offset,
            shape: t.shape.clone(),
            strides: t.strides.clone(),
            numel,
        });
    }
    let mut expected = 1usize;
    let mut contiguous = true;
    for (&d, &s) in t.shape.iter().zip(&t.strides).rev() {
        if d != 1 && s != expected {
            contiguous = false;
        }
        expected *= d;
    }
    Ok(tensor(if contiguous {
        let start = e.start + offset * es;
        Placement::Contiguous(start..start + n * es)
    } else {
        Placement::Strided {
            storage: e.start..e.start + numel * es,
            offset,
            strides: t.strides.clone(),
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `torch.save({"w": torch.arange(6.).reshape(2, 3).t(), "b": ...})`-like archive: one
    /// transposed view and one contiguous slice of the same storage.
    fn archive(pickle: &[u8], storage: &[u8]) -> Vec<u8> {
        zip::tests::write(&[
            ("m/data.pkl", pickle),
            ("m/data/0", storage),
            ("m/version", b"3\n"),
        ])
    }

    fn tensor_pickle(key: &str, offset: u8, shape: &[u8], strides: &[u8], numel: u8) -> Vec<u8> {
        let mut p = b"\x80\x02}(X\x01\x00\x00\x00t".to_vec();
        p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((X\x07\x00\x00\x00storage");
        p.extend_from_slice(b"ctorch\nFloatStorage\n");
        p.push(b'X');
        p.extend_from_slice(&(key.len() as u32).to_le_bytes());
        p.extend_from_slice(key.as_bytes());
        p.extend_from_slice(b"X\x03\x00\x00\x00cpuK");
        p.push(numel);
        p.extend_from_slice(b"tQK");
        p.push(offset);
        for dims in [shape, strides] {
            p.push(b'(');
            for &d in dims {
                p.extend_from_slice(&[b'K', d]);
            }
            p.push(b't');
        }
        p.extend_from_slice(b"\x89ccollections\nOrderedDict\n)RtRu.");
        p
    }

    #[test]
    fn a_transposed_view_is_gathered_and_a_slice_is_borrowed() {
        let values: Vec<u8> = (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect();
        let a = archive(&tensor_pickle("0", 0, &[3, 2], &[1, 3], 6), &values);
        let f = parse(&a).unwrap();
        let (name, t) = &f.tensors[0];
        assert_eq!(name, "t");
        assert!(matches!(t.placement, Placement::Strided { .. }));
        let got: Vec<f32> = t
            .bytes(&a)
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(got, [0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        let a = archive(&tensor_pickle("0", 2, &[2, 2], &[2, 1], 6), &values);
        let f = parse(&a).unwrap();
        let t = &f.tensors[0].1;
        assert!(matches!(t.placement, Placement::Contiguous(_)));
        assert_eq!(t.bytes(&a)[..4], 2f32.to_le_bytes());
    }

    #[test]
    fn files_that_are_no_torch_zip_archive_are_refused_with_the_cause() {
        assert!(matches!(parse(b"\x80\x02}."), Err(TorchError::Legacy)));
        assert!(matches!(parse(b"{}"), Err(TorchError::NotZip)));
        assert!(matches!(
            parse(b"PK\x03\x04"),
            Err(TorchError::Zip(ZipError::TooShort { len: 4 }))
        ));
        let a = zip::tests::write(&[("m/version", b"3\n")]);
        assert!(matches!(parse(&a), Err(TorchError::DataPkl { found: 0 })));
        let a = archive(b"\x80\x02\x01.", &[]);
        let e = parse(&a).unwrap_err();
        assert_eq!(
            e,
            TorchError::Pickle {
                entry: "m/data.pkl".into(),
                source: PickleError::UnknownOpcode { opcode: 1, at: 2 }
            }
        );
        assert!(
            e.to_string().starts_with("m/data.pkl: pickle opcode 0x01"),
            "{e}"
        );
    }

    #[test]
    fn missing_storages_and_views_past_them_are_refused() {
        let values: Vec<u8> = (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect();
        let a = archive(&tensor_pickle("7", 0, &[2, 3], &[3, 1], 6), &values);
        let e = parse(&a).unwrap_err();
        assert_eq!(
            e,
            TorchError::Tensor {
                name: "t".into(),
                source: TensorError::MissingStorage {
                    entry: "m/data/7".into()
                }
            }
        );
        assert!(e.to_string().contains("m/data/7 is missing"), "{e}");
        let a = archive(&tensor_pickle("0", 1, &[2, 3], &[3, 1], 6), &values);
        let e = parse(&a).unwrap_err();
        assert!(
            matches!(
                &e,
                TorchError::Tensor {
                    source: TensorError::ViewPastStorage { offset: 1, .. },
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("reaches past"), "{e}");
        let a = archive(&tensor_pickle("0", 0, &[2, 3], &[3, 1], 9), &values);
        assert!(parse(&a)
            .unwrap_err()
            .to_string()
            .contains("fewer than 9 elements"));
        let mut unknown = tensor_pickle("0", 0, &[2, 3], &[3, 1], 6);
        let at = unknown
            .windows(12)
            .position(|w| w == b"FloatStorage")
            .unwrap();
        unknown.splice(at..at + 12, b"ComplexFloatStorage".iter().copied());
        let a = archive(&unknown, &values);
        let e = parse(&a).unwrap_err();
        assert!(
            matches!(
                &e,
                TorchError::Pickle {
                    source: PickleError::UnsupportedGlobal { .. },
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("torch.ComplexFloatStorage"), "{e}");
    }
}
