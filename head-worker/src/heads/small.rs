//! What the small docked heads (progress, affordance) share: their config table and the dock.

use crate::construct::construct;
use crate::head::{HeadBuildError, HeadLoadError};
use checkpoint::WeightSource;
use models::fusion::full::{DockConfig, Fusion};
use serde::Deserialize;
use shm_types::KvShape;
use std::path::PathBuf;
use wam_runtime::config::HeadEntry;

/// `[heads.NAME]` of a small docked head: the docking interface's width and variants.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SmallHeadConfig {
    pub num_heads: usize,
    pub head_dim: usize,
    pub eps: f64,
    #[serde(default)]
    pub fusion: Fusion,
    #[serde(default = "yes")]
    pub rope_align: bool,
    #[serde(default)]
    pub weights: Option<PathBuf>,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub threads: Option<usize>,
}

fn yes() -> bool {
    true
}

impl SmallHeadConfig {
    /// Heads and head_dim at least 1, head_dim even (RoPE pairs).
    pub fn check_table(&self, _kv: &KvShape) -> Result<(), String> {
        crate::construct::at_least_one(&[
            ("num_heads", self.num_heads),
            ("head_dim", self.head_dim),
        ])?;
        if !self.head_dim.is_multiple_of(2) {
            return Err(format!(
                "head_dim = {}: must be even (RoPE pairs)",
                self.head_dim
            ));
        }
        Ok(())
    }

    /// One fused layer (L_a = 1) of this width.
    pub fn dock_config(&self) -> DockConfig {
        DockConfig {
            num_heads: self.num_heads,
            head_dim: self.head_dim,
            num_layers: 1,
            fusion: self.fusion,
            rope_align: self.rope_align,
            eps: self.eps,
            rope_theta: 10000.0,
        }
    }
}

crate::head_table!(SmallHeadConfig);

/// Builds a small head through the one construction path ([`construct`]).
pub fn build_small<T>(
    entry: &HeadEntry,
    kv: KvShape,
    build: impl FnOnce(
        &mut dyn WeightSource,
        &SmallHeadConfig,
        KvShape,
        usize,
    ) -> Result<T, HeadLoadError>,
) -> Result<T, HeadBuildError> {
    construct(entry, kv, |w, cfg: SmallHeadConfig, kv, threads| {
        build(w, &cfg, kv, threads)
    })
}
