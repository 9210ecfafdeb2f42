//! Where every K, V and context value lies in a KV payload (docs/design.md §2, in values of the
//! payload's dtype, row-major): layer ℓ, then K before V, then token j, then channel c,
//! `offset(ℓ, kv, j, c) = ((ℓ·2 + kv)·S_v + j)·D'_v + c`; then the raw context section
//! `[context_rows, text_dim]`; then, when the payload has them, every layer's keys before their
//! norm and RoPE `[L_v, S_v, D'_v]`. And the split of a head's channels by the 3D RoPE.

use crate::dtype::KvDtype;

/// K or V of one layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KvPart {
    K = 0,
    V = 1,
}

/// The head_dim of a 3D-RoPE split is invalid.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "head_dim {head_dim} has no valid 3D RoPE split: d_h = d_w = head_dim div 3 = {d_hw} must be \
     even and d_t = head_dim - 2*d_hw = {d_t} must be even and positive; choose a head_dim such as 64 or 128"
)]
pub struct RopeSplitError {
    pub head_dim: u32,
    pub d_hw: u32,
    pub d_t: u32,
}

/// The channels of a head rotated by (t, h, w): d_h = d_w = D div 3, d_t = D − 2·d_h (docs/design.md §4).
pub fn rope3d_split(head_dim: u32) -> Result<[u32; 3], RopeSplitError> {
    let d_hw = head_dim / 3;
    let d_t = head_dim.saturating_sub(2 * d_hw);
    if !d_hw.is_multiple_of(2) || !d_t.is_multiple_of(2) || d_t == 0 || d_hw == 0 {
        return Err(RopeSplitError {
            head_dim,
            d_hw,
            d_t,
        });
    }
    Ok([d_t, d_hw, d_hw])
}

/// Offsets into a KV payload (in values, whatever their dtype).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KvLayout {
    pub num_layers: usize,
    pub num_tokens: usize,
    pub kv_dim: usize,
    pub context_rows: usize,
    pub text_dim: usize,
    /// Every layer's keys before their norm and RoPE follow the context.
    pub raw_keys: bool,
}

impl KvLayout {
    /// `((ℓ·2 + kv)·S_v + j)·D'_v + c`.
    #[inline]
    pub fn offset(&self, layer: usize, part: KvPart, token: usize, channel: usize) -> usize {
        ((layer * 2 + part as usize) * self.num_tokens + token) * self.kv_dim + channel
    }

    /// Values in one layer's K (or V): `S_v · D'_v`.
    pub fn section_len(&self) -> usize {
        self.num_tokens * self.kv_dim
    }

    /// Values of all layers' K and V, before the context section.
    pub fn kv_len(&self) -> usize {
        self.num_layers * 2 * self.section_len()
    }

    pub fn context_offset(&self) -> usize {
        self.kv_len()
    }

    pub fn context_len(&self) -> usize {
        self.context_rows * self.text_dim
    }

    /// Where the raw keys begin (after the context section).
    pub fn raw_keys_offset(&self) -> usize {
        self.kv_len() + self.context_len()
    }

    /// Values of the raw keys section: `L_v · S_v · D'_v`, or none.
    pub fn raw_keys_len(&self) -> usize {
        if self.raw_keys {
            self.num_layers * self.section_len()
        } else {
            0
        }
    }

    /// Range of layer ℓ's raw keys `[S_v, D'_v]` (the layout must have them).
    pub fn raw_k(&self, layer: usize) -> std::ops::Range<usize> {
        debug_assert!(self.raw_keys, "a layout without raw keys");
        let start = self.raw_keys_offset() + layer * self.section_len();
        start..start + self.section_len()
    }

    /// Values in the whole payload.
    pub fn total_len(&self) -> usize {
        self.kv_len() + self.context_len() + self.raw_keys_len()
    }

    /// Bytes of the whole payload in `dtype`.
    pub fn total_bytes(&self, dtype: KvDtype) -> usize {
        self.total_len() * dtype.size()
    }

    /// Range of one layer's K or V, `[S_v, D'_v]` row-major.
    pub fn section(&self, layer: usize, part: KvPart) -> std::ops::Range<usize> {
        let start = self.offset(layer, part, 0, 0);
        start..start + self.section_len()
    }

    pub fn context(&self) -> std::ops::Range<usize> {
        self.context_offset()..self.context_offset() + self.context_len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rope_split_matches_design() {
        // D = 128 gives 22 + 21 + 21 pairs.
        assert_eq!(rope3d_split(128), Ok([44, 42, 42]));
        assert_eq!(rope3d_split(32), Ok([12, 10, 10]));
        // 64 div 3 = 21 is odd: no valid split.
        assert!(rope3d_split(64).is_err());
        // 48 div 3 = 16, d_t = 16; 8 div 3 = 2, d_t = 4.
        assert_eq!(rope3d_split(48), Ok([16, 16, 16]));
        assert_eq!(rope3d_split(8), Ok([4, 2, 2]));
        assert!(rope3d_split(9).is_err());
        // 40 div 3 = 13 is odd.
        let e = rope3d_split(40).unwrap_err();
        assert!(e.to_string().contains("head_dim 40"), "{e}");
    }
}
