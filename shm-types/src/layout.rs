//! The KV cache's shape as the headers carry it, the dock check, and the zero-copy view of a
//! sample: the pure layout, shape and cache types are `kv-format`'s (re-exported here).
//!
//! Layout (docs/design.md §2, in values of the header's dtype, row-major): for layer ℓ, then K
//! before V, then token j, then channel c: `offset(ℓ, kv, j, c) = ((ℓ·2 + kv)·S_v + j)·D'_v + c`,
//! followed by the raw context section `[context_rows, text_dim]`, and, when the header's
//! `sections` has [`KV_SECTION_RAW_KEYS`], every layer's keys before their norm and RoPE
//! `[L_v, S_v, D'_v]`.

use crate::abi::{KvHeader, ABI_VERSION, KV_SECTION_RAW_KEYS};
use crate::dtype::{KvDtype, KvValues};
pub use kv_format::layout::{rope3d_split, KvLayout, KvPart, RopeSplitError};
pub use kv_format::shape::{KvCache, KvShape};

/// The KV cache's shape as a header carries it (docs/design.md §2).
impl KvHeader {
    /// Reads the shape a hub wrote into a KV header.
    pub fn shape(&self) -> KvShape {
        let h = self;
        KvShape {
            num_layers: h.num_layers,
            grid: h.grid,
            num_heads: h.num_heads,
            head_dim: h.head_dim,
            rope_split: h.rope_split,
            rope_theta: h.rope_theta,
            context_rows: h.context_rows,
            text_dim: h.text_dim,
            raw_keys: h.sections & KV_SECTION_RAW_KEYS != 0,
        }
    }

    /// Writes `shape`, its fingerprint, the dtype and the payload length into this header.
    pub fn write_shape(&mut self, shape: &KvShape, dtype: KvDtype) {
        let (h, s) = (self, shape);
        h.abi_version = ABI_VERSION;
        h.dtype = dtype as u32;
        h.num_layers = s.num_layers;
        h.num_tokens = s.num_tokens();
        h.grid = s.grid;
        h.kv_dim = s.kv_dim();
        h.num_heads = s.num_heads;
        h.head_dim = s.head_dim;
        h.rope_split = s.rope_split;
        h.rope_theta = s.rope_theta;
        h.context_rows = s.context_rows;
        h.text_dim = s.text_dim;
        h.fingerprint = s.fingerprint();
        h.sections = if s.raw_keys { KV_SECTION_RAW_KEYS } else { 0 };
        h.payload_len = s.layout().total_len() as u64;
    }

    /// A head expecting `expected` docks on the hub that wrote this header only if the ABI version, the
    /// fingerprint and the context section agree, the dtype is one this build knows, and the
    /// sample's `sample_words` storage words hold the values they imply.
    pub fn check_dock(&self, expected: &KvShape, sample_words: usize) -> Result<(), DockError> {
        let header = self;
        if header.abi_version != ABI_VERSION {
            return Err(DockError::AbiVersion {
                expected: ABI_VERSION,
                found: header.abi_version,
            });
        }
        let found = header.shape();
        let fingerprint_ok = header.fingerprint == expected.fingerprint()
            && found.fingerprint() == header.fingerprint;
        if !fingerprint_ok
            || found.context_rows != expected.context_rows
            || found.text_dim != expected.text_dim
            || found.raw_keys != expected.raw_keys
        {
            return Err(DockError::ShapeMismatch {
                expected: Box::new(*expected),
                found: Box::new(found),
            });
        }
        let dtype = KvDtype::from_u32(header.dtype).ok_or(DockError::Dtype {
            found: header.dtype,
        })?;
        let want = expected.layout().total_len();
        if sample_words != dtype.words(want) || header.payload_len != want as u64 {
            return Err(DockError::PayloadLength {
                expected: want,
                dtype,
                header: header.payload_len,
                words: sample_words,
            });
        }
        Ok(())
    }
}

/// Why a head refuses to read a hub's KV.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DockError {
    #[error("the hub speaks ABI version {found}, this head speaks {expected}: rebuild both from one checkout")]
    AbiVersion { expected: u32, found: u32 },
    #[error(
        "KV shape mismatch: this head expects {expected}, but the hub publishes {found}; \
         configure the head for the hub's model (the [hub.model] table and the frame shape) or start the matching hub"
    )]
    ShapeMismatch {
        expected: Box<KvShape>,
        found: Box<KvShape>,
    },
    /// The header names a dtype this build does not know.
    #[error("the hub publishes KV of dtype code {found}; this head knows 0 (f32) and 1 (bf16): rebuild both from one checkout")]
    Dtype { found: u32 },
    /// The header's value count or the sample's size disagrees with the shape.
    #[error(
        "KV payload length mismatch: the shape implies {expected} {dtype} values ({} storage words), \
         the header says {header} values and the sample holds {words} words; the hub is broken or speaks another layout",
        dtype.words(*expected)
    )]
    PayloadLength {
        expected: usize,
        dtype: KvDtype,
        header: u64,
        words: usize,
    },
}

/// A zero-copy view of one KV cache as it lies in shared memory, in the header's dtype: the
/// header it came with, and the cache ([`KvCache`], which it dereferences to).
#[derive(Debug, Clone, Copy)]
pub struct KvCacheView<'a> {
    pub header: &'a KvHeader,
    cache: KvCache<'a>,
}

impl<'a> KvCacheView<'a> {
    /// Checks `payload` against the layout; the caller has checked the shape
    /// ([`KvHeader::check_dock`]).
    pub fn new(header: &'a KvHeader, layout: KvLayout, payload: KvValues<'a>) -> Option<Self> {
        Some(Self {
            header,
            cache: KvCache::new(layout, payload)?,
        })
    }

    /// Views a sample's storage `words` as the header's dtype: `None` when the dtype is unknown
    /// or the words are not exactly the layout's.
    pub fn from_words(header: &'a KvHeader, layout: KvLayout, words: &'a [f32]) -> Option<Self> {
        let dtype = KvDtype::from_u32(header.dtype)?;
        Some(Self {
            header,
            cache: KvCache::from_words(layout, words, dtype)?,
        })
    }

    /// The cache without its header (what the models read).
    pub fn cache(&self) -> &KvCache<'a> {
        &self.cache
    }

    /// The whole payload (all layers, then the context, then any raw keys).
    pub fn payload(&self) -> KvValues<'a> {
        self.cache.values()
    }
}

impl<'a> std::ops::Deref for KvCacheView<'a> {
    type Target = KvCache<'a>;

    fn deref(&self) -> &KvCache<'a> {
        &self.cache
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn paper() -> KvShape {
        KvShape::wan(30, [1, 7, 14], (24, 128), (129, 4096)).unwrap()
    }

    #[test]
    fn paper_layout_offsets() {
        let l = paper().layout();
        assert_eq!(l.section_len(), 98 * 3072);
        assert_eq!(l.kv_len(), 30 * 2 * 98 * 3072);
        // 72.2 MB of KV (docs/design.md §9) plus the context.
        assert_eq!(l.kv_len() * 4, 72_253_440);
        assert_eq!(l.total_len(), 30 * 2 * 98 * 3072 + 129 * 4096);
        assert_eq!(l.offset(0, KvPart::K, 0, 0), 0);
        assert_eq!(l.offset(0, KvPart::K, 0, 5), 5);
        assert_eq!(l.offset(0, KvPart::K, 1, 0), 3072);
        assert_eq!(l.offset(0, KvPart::V, 0, 0), 98 * 3072);
        assert_eq!(l.offset(1, KvPart::K, 0, 0), 2 * 98 * 3072);
        assert_eq!(
            l.offset(2, KvPart::V, 3, 4),
            ((2 * 2 + 1) * 98 + 3) * 3072 + 4
        );
        assert_eq!(l.offset(29, KvPart::V, 97, 3071) + 1, l.context_offset());
        assert_eq!(l.context(), l.kv_len()..l.total_len());
    }

    #[test]
    fn fingerprint_changes_with_every_shape_field() {
        let base = paper();
        let fp = base.fingerprint();
        assert_eq!(fp, paper().fingerprint());
        let variants = [
            KvShape {
                num_layers: 29,
                ..base
            },
            KvShape {
                grid: [1, 14, 7],
                ..base
            },
            KvShape {
                num_heads: 12,
                head_dim: 256,
                rope_split: [86, 84, 84],
                ..base
            },
            KvShape {
                rope_split: [42, 44, 42],
                ..base
            },
            KvShape {
                rope_theta: 20000.0,
                ..base
            },
        ];
        for v in variants {
            assert_ne!(v.fingerprint(), fp, "{v}");
        }
    }

    #[test]
    fn dock_check_names_both_shapes() {
        let hub = paper();
        let mut h = KvHeader::default();
        h.write_shape(&hub, KvDtype::F32);
        let n = hub.layout().total_len();
        assert_eq!(h.check_dock(&hub, n), Ok(()));
        // bf16: half the words for the same values; the f32 word count is refused then.
        let mut hb = h;
        hb.write_shape(&hub, KvDtype::Bf16);
        assert_eq!(hb.dtype, 1);
        assert_eq!(hb.check_dock(&hub, n.div_ceil(2)), Ok(()));
        let msg = hb.check_dock(&hub, n).unwrap_err().to_string();
        assert!(msg.contains("bf16 values"), "{msg}");
        hb.dtype = 7;
        assert_eq!(
            hb.check_dock(&hub, n.div_ceil(2)),
            Err(DockError::Dtype { found: 7 })
        );
        let head = KvShape {
            num_layers: 2,
            ..hub
        };
        let err = h.check_dock(&head, n).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("expects 2 layers"), "{msg}");
        assert!(msg.contains("publishes 30 layers"), "{msg}");
        // A context section of another size is refused too.
        let head = KvShape {
            context_rows: 1,
            ..hub
        };
        assert!(matches!(
            h.check_dock(&head, n),
            Err(DockError::ShapeMismatch { .. })
        ));
        // So is a payload that disagrees with the header.
        assert!(matches!(
            h.check_dock(&hub, n - 1),
            Err(DockError::PayloadLength { .. })
        ));
        h.abi_version += 1;
        assert!(matches!(
            h.check_dock(&hub, n),
            Err(DockError::AbiVersion { .. })
        ));
    }

    #[test]
    fn view_slices_the_sections() {
        let shape = KvShape::wan(2, [1, 1, 3], (1, 6), (2, 4)).unwrap();
        let layout = shape.layout();
        let payload: Vec<f32> = (0..layout.total_len()).map(|i| i as f32).collect();
        let mut h = KvHeader::default();
        h.write_shape(&shape, KvDtype::F32);
        let view = KvCacheView::from_words(&h, layout, &payload).unwrap();
        assert_eq!(view.k(0).get(0), 0.0);
        assert_eq!(view.v(0).get(0), 18.0);
        assert_eq!(view.k(1).get(7), (2 * 18 + 7) as f32);
        assert_eq!(view.context().as_f32(), Some(&payload[72..80]));
        assert_eq!(view.kv_bytes(), 72 * 4);
        assert!(KvCacheView::from_words(&h, layout, &payload[1..]).is_none());
        assert!(view.raw_k(0).is_none());
        // With the raw keys section: after the context, one [S_v, D'_v] block per layer.
        let raw = KvShape {
            raw_keys: true,
            ..shape
        };
        let rl = raw.layout();
        assert_eq!(rl.total_len(), layout.total_len() + 2 * 18);
        assert_eq!(rl.raw_k(1), 80 + 18..80 + 36);
        assert_eq!(rl.context(), layout.context());
        let raw_payload: Vec<f32> = (0..rl.total_len()).map(|i| i as f32).collect();
        let mut raw_h = KvHeader::default();
        raw_h.write_shape(&raw, KvDtype::F32);
        assert_eq!(raw_h.sections, crate::abi::KV_SECTION_RAW_KEYS);
        assert_eq!(raw_h.shape(), raw);
        let raw_view = KvCacheView::from_words(&raw_h, rl, &raw_payload).unwrap();
        assert_eq!(raw_view.raw_k(1).unwrap().get(0), 98.0);
        assert_eq!(raw_view.context().as_f32(), Some(&raw_payload[72..80]));
        // A head that expects the raw keys refuses a hub without them, and the other way round.
        assert!(matches!(raw_h.check_dock(&raw, rl.total_len()), Ok(())));
        let msg = raw_h
            .check_dock(&shape, rl.total_len())
            .unwrap_err()
            .to_string();
        assert!(msg.contains("raw keys"), "{msg}");
        // The same values as bf16 (small integers are exact), two a word.
        let bits: Vec<u16> = payload.iter().map(|&v| crate::dtype::to_bf16(v)).collect();
        let words: Vec<f32> = bits
            .chunks(2)
            .map(|p| f32::from_bits(u32::from(p[0]) | u32::from(p[1]) << 16))
            .collect();
        h.write_shape(&shape, KvDtype::Bf16);
        let view = KvCacheView::from_words(&h, layout, &words).unwrap();
        assert_eq!(view.dtype(), KvDtype::Bf16);
        assert_eq!(view.v(0).get(0), 18.0);
        assert_eq!(view.k(1).get(7), (2 * 18 + 7) as f32);
        assert_eq!(view.context().to_f32_vec(), &payload[72..80]);
        assert_eq!(view.kv_bytes(), 72 * 2);
        assert!(KvCacheView::from_words(&h, layout, &payload).is_none());
    }
}
