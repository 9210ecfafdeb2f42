//! The frame encoder's `[hub.vae]` table.

use serde::{Deserialize, Serialize};

/// The encoder's dimensions: the `[hub.vae]` table of a pipeline file (docs/design.md §5.6 and §7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub dim: usize,
    pub z_dim: usize,
    pub dim_mult: Vec<usize>,
    pub num_res_blocks: usize,
    pub temporal_downsample: Vec<bool>,
}

impl Config {
    /// Wan2.2's encoder: `_video_vae`'s defaults in `wan/modules/vae2_2.py` (dim 160, z_dim 48,
    /// dim_mult [1, 2, 4, 4], 2 residual blocks, temporal downsampling [False, True, True]).
    pub fn wan22() -> Self {
        Self {
            dim: 160,
            z_dim: 48,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            temporal_downsample: vec![false, true, true],
        }
    }
}
