//! Where every K, V and context value lies in a KV payload, and the model fingerprint.
//!
//! Layout (docs/design.md §2, in values of the header's dtype, row-major): for layer ℓ, then K before V, then token j, then
//! channel c: `offset(ℓ, kv, j, c) = ((ℓ·2 + kv)·S_v + j)·D'_v + c`, followed by the raw
//! context section `[context_rows, text_dim]`, and, when the header's `sections` has
//! [`KV_SECTION_RAW_KEYS`], every layer's keys before their norm and RoPE `[L_v, S_v, D'_v]`.

use crate::abi::{KvHeader, ABI_VERSION, KV_SECTION_RAW_KEYS};
use crate::dtype::{KvDtype, KvValues};
pub use kv_format::layout::{rope3d_split, KvLayout, KvPart, RopeSplitError};
use std::fmt;

/// The shape of the hub's KV cache: what a docked head must agree with before it reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KvShape {
    pub num_layers: u32,
    /// Token grid (f, h, w).
    pub grid: [u32; 3],
    pub num_heads: u32,
    pub head_dim: u32,
    pub rope_split: [u32; 3],
    pub rope_theta: f64,
    pub context_rows: u32,
    pub text_dim: u32,
    /// The payload also holds every layer's keys before their norm and RoPE
    /// ([`KV_SECTION_RAW_KEYS`]).
    pub raw_keys: bool,
}

impl KvShape {
    pub fn num_tokens(&self) -> u32 {
        self.grid.iter().product()
    }

    /// D'_v = heads × head_dim.
    pub fn kv_dim(&self) -> u32 {
        self.num_heads * self.head_dim
    }

    pub fn layout(&self) -> KvLayout {
        KvLayout {
            num_layers: self.num_layers as usize,
            num_tokens: self.num_tokens() as usize,
            kv_dim: self.kv_dim() as usize,
            context_rows: self.context_rows as usize,
            text_dim: self.text_dim as usize,
            raw_keys: self.raw_keys,
        }
    }

    /// FNV-1a 64 over the hub's shape: layers, tokens (and grid), width, heads, head_dim and the
    /// RoPE layout. The context section is checked beside it (see [`KvShape::check_dock`]).
    pub fn fingerprint(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        eat(b"wam-kv-fingerprint-v1");
        for v in [
            self.num_layers,
            self.num_tokens(),
            self.grid[0],
            self.grid[1],
            self.grid[2],
            self.kv_dim(),
            self.num_heads,
            self.head_dim,
            self.rope_split[0],
            self.rope_split[1],
            self.rope_split[2],
        ] {
            eat(&v.to_le_bytes());
        }
        eat(&self.rope_theta.to_bits().to_le_bytes());
        h
    }

    /// Reads the shape a hub wrote into a KV header.
    pub fn from_header(h: &KvHeader) -> Self {
        Self {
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

    /// Writes this shape, its fingerprint, the dtype and the payload length into a KV header.
    pub fn write_header(&self, h: &mut KvHeader, dtype: KvDtype) {
        h.abi_version = ABI_VERSION;
        h.dtype = dtype as u32;
        h.num_layers = self.num_layers;
        h.num_tokens = self.num_tokens();
        h.grid = self.grid;
        h.kv_dim = self.kv_dim();
        h.num_heads = self.num_heads;
        h.head_dim = self.head_dim;
        h.rope_split = self.rope_split;
        h.rope_theta = self.rope_theta;
        h.context_rows = self.context_rows;
        h.text_dim = self.text_dim;
        h.fingerprint = self.fingerprint();
        h.sections = if self.raw_keys {
            KV_SECTION_RAW_KEYS
        } else {
            0
        };
        h.payload_len = self.layout().total_len() as u64;
    }

    /// A head expecting `self` docks on a hub that publishes `header` only if the ABI version, the
    /// fingerprint and the context section agree, the dtype is one this build knows, and the
    /// sample's `sample_words` storage words hold the values they imply.
    pub fn check_dock(&self, header: &KvHeader, sample_words: usize) -> Result<(), DockError> {
        if header.abi_version != ABI_VERSION {
            return Err(DockError::AbiVersion {
                expected: ABI_VERSION,
                found: header.abi_version,
            });
        }
        let found = KvShape::from_header(header);
        let fingerprint_ok =
            header.fingerprint == self.fingerprint() && found.fingerprint() == header.fingerprint;
        if !fingerprint_ok
            || found.context_rows != self.context_rows
            || found.text_dim != self.text_dim
            || found.raw_keys != self.raw_keys
        {
            return Err(DockError::ShapeMismatch {
                expected: Box::new(*self),
                found: Box::new(found),
            });
        }
        let dtype = KvDtype::from_u32(header.dtype).ok_or(DockError::Dtype {
            found: header.dtype,
        })?;
        let want = self.layout().total_len();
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

impl fmt::Display for KvShape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [t, h, w] = self.rope_split;
        write!(
            f,
            "{} layers x {} tokens (grid {}x{}x{}) x {} channels ({} heads x {}, RoPE 3D t{}/h{}/w{} theta {}), \
             context {} x {}{} [fingerprint {:016x}]",
            self.num_layers,
            self.num_tokens(),
            self.grid[0],
            self.grid[1],
            self.grid[2],
            self.kv_dim(),
            self.num_heads,
            self.head_dim,
            t,
            h,
            w,
            self.rope_theta,
            self.context_rows,
            self.text_dim,
            if self.raw_keys {
                ", raw keys"
            } else {
                ""
            },
            self.fingerprint()
        )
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

/// A zero-copy view of one KV cache as it lies in shared memory, in the header's dtype.
#[derive(Debug, Clone, Copy)]
pub struct KvCacheView<'a> {
    pub header: &'a KvHeader,
    pub layout: KvLayout,
    payload: KvValues<'a>,
}

impl<'a> KvCacheView<'a> {
    /// Checks `payload` against the layout; the caller has checked the shape (`check_dock`).
    pub fn new(header: &'a KvHeader, layout: KvLayout, payload: KvValues<'a>) -> Option<Self> {
        (payload.len() == layout.total_len()).then_some(Self {
            header,
            layout,
            payload,
        })
    }

    /// Views a sample's storage `words` as the header's dtype: `None` when the dtype is unknown
    /// or the words are not exactly the layout's.
    pub fn from_words(header: &'a KvHeader, layout: KvLayout, words: &'a [f32]) -> Option<Self> {
        let dtype = KvDtype::from_u32(header.dtype)?;
        if words.len() != dtype.words(layout.total_len()) {
            return None;
        }
        Self::new(
            header,
            layout,
            KvValues::from_words(words, dtype, layout.total_len())?,
        )
    }

    /// The dtype of every value.
    pub fn dtype(&self) -> KvDtype {
        self.payload.dtype()
    }

    /// Layer ℓ's K̂ (normed and 3D-rotated), `[S_v, D'_v]`.
    pub fn k(&self, layer: usize) -> KvValues<'a> {
        self.payload.slice(self.layout.section(layer, KvPart::K))
    }

    /// Layer ℓ's V, `[S_v, D'_v]`.
    pub fn v(&self, layer: usize) -> KvValues<'a> {
        self.payload.slice(self.layout.section(layer, KvPart::V))
    }

    /// The raw context rows `[context_rows, text_dim]`.
    pub fn context(&self) -> KvValues<'a> {
        self.payload.slice(self.layout.context())
    }

    /// Layer ℓ's keys before their norm and RoPE, `[S_v, D'_v]`, where the hub publishes them.
    pub fn raw_k(&self, layer: usize) -> Option<KvValues<'a>> {
        self.layout
            .raw_keys
            .then(|| self.payload.slice(self.layout.raw_k(layer)))
    }

    /// The whole payload (all layers, then the context, then any raw keys).
    pub fn payload(&self) -> KvValues<'a> {
        self.payload
    }

    /// Bytes of every layer's K and V (the context section left out).
    pub fn kv_bytes(&self) -> u64 {
        (self.layout.kv_len() * self.dtype().size()) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn paper() -> KvShape {
        KvShape {
            num_layers: 30,
            grid: [1, 7, 14],
            num_heads: 24,
            head_dim: 128,
            rope_split: rope3d_split(128).unwrap(),
            rope_theta: 10000.0,
            context_rows: 129,
            text_dim: 4096,
            raw_keys: false,
        }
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
        hub.write_header(&mut h, KvDtype::F32);
        let n = hub.layout().total_len();
        assert_eq!(hub.check_dock(&h, n), Ok(()));
        // bf16: half the words for the same values; the f32 word count is refused then.
        let mut hb = h;
        hub.write_header(&mut hb, KvDtype::Bf16);
        assert_eq!(hb.dtype, 1);
        assert_eq!(hub.check_dock(&hb, n.div_ceil(2)), Ok(()));
        let msg = hub.check_dock(&hb, n).unwrap_err().to_string();
        assert!(msg.contains("bf16 values"), "{msg}");
        hb.dtype = 7;
        assert_eq!(
            hub.check_dock(&hb, n.div_ceil(2)),
            Err(DockError::Dtype { found: 7 })
        );
        let head = KvShape {
            num_layers: 2,
            ..hub
        };
        let err = head.check_dock(&h, n).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("expects 2 layers"), "{msg}");
        assert!(msg.contains("publishes 30 layers"), "{msg}");
        // A context section of another size is refused too.
        let head = KvShape {
            context_rows: 1,
            ..hub
        };
        assert!(matches!(
            head.check_dock(&h, n),
            Err(DockError::ShapeMismatch { .. })
        ));
        // So is a payload that disagrees with the header.
        assert!(matches!(
            hub.check_dock(&h, n - 1),
            Err(DockError::PayloadLength { .. })
        ));
        h.abi_version += 1;
        assert!(matches!(
            hub.check_dock(&h, n),
            Err(DockError::AbiVersion { .. })
        ));
    }

    #[test]
    fn view_slices_the_sections() {
        let shape = KvShape {
            num_layers: 2,
            grid: [1, 1, 3],
            num_heads: 1,
            head_dim: 6,
            rope_split: rope3d_split(6).unwrap(),
            rope_theta: 10000.0,
            context_rows: 2,
            text_dim: 4,
            raw_keys: false,
        };
        let layout = shape.layout();
        let payload: Vec<f32> = (0..layout.total_len()).map(|i| i as f32).collect();
        let mut h = KvHeader::default();
        shape.write_header(&mut h, KvDtype::F32);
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
        raw.write_header(&mut raw_h, KvDtype::F32);
        assert_eq!(raw_h.sections, crate::abi::KV_SECTION_RAW_KEYS);
        assert_eq!(KvShape::from_header(&raw_h), raw);
        let raw_view = KvCacheView::from_words(&raw_h, rl, &raw_payload).unwrap();
        assert_eq!(raw_view.raw_k(1).unwrap().get(0), 98.0);
        assert_eq!(raw_view.context().as_f32(), Some(&raw_payload[72..80]));
        // A head that expects the raw keys refuses a hub without them, and the other way round.
        assert!(matches!(raw.check_dock(&raw_h, rl.total_len()), Ok(())));
        let msg = shape
            .check_dock(&raw_h, rl.total_len())
            .unwrap_err()
            .to_string();
        assert!(msg.contains("raw keys"), "{msg}");
        // The same values as bf16 (small integers are exact), two a word.
        let bits: Vec<u16> = payload.iter().map(|&v| crate::dtype::to_bf16(v)).collect();
        let words: Vec<f32> = bits
            .chunks(2)
            .map(|p| f32::from_bits(u32::from(p[0]) | u32::from(p[1]) << 16))
            .collect();
        shape.write_header(&mut h, KvDtype::Bf16);
        let view = KvCacheView::from_words(&h, layout, &words).unwrap();
        assert_eq!(view.dtype(), KvDtype::Bf16);
        assert_eq!(view.v(0).get(0), 18.0);
        assert_eq!(view.k(1).get(7), (2 * 18 + 7) as f32);
        assert_eq!(view.context().to_f32_vec(), &payload[72..80]);
        assert_eq!(view.kv_bytes(), 72 * 2);
        assert!(KvCacheView::from_words(&h, layout, &payload).is_none());
    }
}
