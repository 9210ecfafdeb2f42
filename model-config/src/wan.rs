//! The hub DiT's `[hub.model]` table.

use serde::{Deserialize, Serialize};

/// The DiT's dimensions: the `[hub.model]` table of a pipeline file, exactly the keys of docs/design.md §7.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub num_layers: usize,
    pub in_dim: usize,
    pub patch: [usize; 3],
    pub text_dim: usize,
    pub freq_dim: usize,
    pub eps: f64,
    /// 0: no proprio row in the context.
    pub proprio_dim: usize,
    pub rope_theta: f64,
}

impl Config {
    /// Wan2.2-TI2V-5B, the paper's video expert: Wan2.2's `wan/configs/wan_ti2v_5B.py` (dim 3072,
    /// ffn_dim 14336, 24 heads of 128, 30 layers, freq_dim 256, text_dim 4096, eps 1e-6, the
    /// 48-channel latent of its VAE in patches of (1, 2, 2)), RoPE's θ = 10000 of `rope_params` in
    /// `wan/modules/model.py`, and Fast-WAM's 8-dimensional proprio row (`proprio_encoder`,
    /// `src/fastwam/models/wan22/wan_video_dit.py`). The `paper` preset's `[hub.model]`.
    pub fn wan22_ti2v_5b() -> Self {
        Self {
            dim: 3072,
            ffn_dim: 14336,
            num_heads: 24,
            head_dim: 128,
            num_layers: 30,
            in_dim: 48,
            patch: [1, 2, 2],
            text_dim: 4096,
            freq_dim: 256,
            eps: 1e-6,
            proprio_dim: 8,
            rope_theta: 10000.0,
        }
    }
}
