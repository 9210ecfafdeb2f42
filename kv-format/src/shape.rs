//! The shape of the hub's KV cache (what a docked head must agree with before it reads), its
//! fingerprint, and a cache read in place: its layout and its values, without any header.

use crate::dtype::{KvDtype, KvValues};
use crate::layout::{KvLayout, KvPart};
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
    /// (a section the header flags).
    pub raw_keys: bool,
}

impl KvShape {
    /// The cache of a hub with Wan's 3D RoPE (the split of [`crate::rope3d_split`], θ = 10000)
    /// and no raw keys: `num_layers` layers on the token `grid`, `num_heads × head_dim`
    /// channels, and a context section of `(rows, text_dim)`.
    pub fn wan(
        num_layers: u32,
        grid: [u32; 3],
        (num_heads, head_dim): (u32, u32),
        (context_rows, text_dim): (u32, u32),
    ) -> Result<Self, crate::RopeSplitError> {
        Ok(Self {
            num_layers,
            grid,
            num_heads,
            head_dim,
            rope_split: crate::rope3d_split(head_dim)?,
            rope_theta: 10000.0,
            context_rows,
            text_dim,
            raw_keys: false,
        })
    }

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
    /// RoPE layout. The context section is checked beside it (by the dock check).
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

/// One KV cache read in place, in its own dtype: every layer's K̂ and V, the context section and
/// any raw keys, located by its layout.
#[derive(Debug, Clone, Copy)]
pub struct KvCache<'a> {
    pub layout: KvLayout,
    values: KvValues<'a>,
}

impl<'a> KvCache<'a> {
    /// `values` laid out by `layout`: `None` unless they are exactly the layout's.
    pub fn new(layout: KvLayout, values: KvValues<'a>) -> Option<Self> {
        (values.len() == layout.total_len()).then_some(Self { layout, values })
    }

    /// Views storage `words` (f32 words, bf16 packed two to a word) as `dtype`: `None` unless
    /// the words are exactly the layout's.
    pub fn from_words(layout: KvLayout, words: &'a [f32], dtype: KvDtype) -> Option<Self> {
        if words.len() != dtype.words(layout.total_len()) {
            return None;
        }
        Self::new(
            layout,
            KvValues::from_words(words, dtype, layout.total_len())?,
        )
    }

    /// The dtype of every value.
    pub fn dtype(&self) -> KvDtype {
        self.values.dtype()
    }

    /// Layer ℓ's K̂ (normed and 3D-rotated), `[S_v, D'_v]`.
    pub fn k(&self, layer: usize) -> KvValues<'a> {
        self.values.slice(self.layout.section(layer, KvPart::K))
    }

    /// Layer ℓ's V, `[S_v, D'_v]`.
    pub fn v(&self, layer: usize) -> KvValues<'a> {
        self.values.slice(self.layout.section(layer, KvPart::V))
    }

    /// The raw context rows `[context_rows, text_dim]`.
    pub fn context(&self) -> KvValues<'a> {
        self.values.slice(self.layout.context())
    }

    /// Layer ℓ's keys before their norm and RoPE, `[S_v, D'_v]`, where the cache has them.
    pub fn raw_k(&self, layer: usize) -> Option<KvValues<'a>> {
        self.layout
            .raw_keys
            .then(|| self.values.slice(self.layout.raw_k(layer)))
    }

    /// Every value (all layers, then the context, then any raw keys).
    pub fn values(&self) -> KvValues<'a> {
        self.values
    }

    /// Bytes of every layer's K and V (the context section left out).
    pub fn kv_bytes(&self) -> u64 {
        (self.layout.kv_len() * self.dtype().size()) as u64
    }
}
