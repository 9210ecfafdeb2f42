//! `kind = "mot"`: Fast-WAM's MoT head, the baseline the DoT action head is measured against:
//! [`models::mot::MotExpert`] behind its `[heads.NAME]` table (docs/design.md §5.4), with each
//! frame's seeded noise and the dataset statistics of the action head.

use crate::construct::construct;
use crate::head::{HeadBuildError, HeadLoadError};
use crate::heads::action::expert_config;
use crate::heads::sampling::{SampledExpert, SamplingHead};
use checkpoint::WeightSource;
use models::expert::ExpertConfig;
use models::mot::MotExpert;
use serde::Deserialize;
use shm_types::{KvCache, KvCacheView, KvShape};
use std::path::PathBuf;
use wam_runtime::config::HeadEntry;

/// `[heads.NAME]` of a MoT head (the action head's keys; heads, head_dim and layers must match
/// the hub's).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MotConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub num_layers: usize,
    pub action_dim: usize,
    pub horizon: usize,
    pub freq_dim: usize,
    pub eps: f64,
    pub steps: usize,
    pub shift: f64,
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// The published dataset statistics, as the action head's `stats` (`wamctl convert fastwam
    /// --stats` copies one): the output then holds the normalized and the denormalized chunk.
    #[serde(default)]
    pub stats: Option<PathBuf>,
    /// As the action head's.
    #[serde(default)]
    pub normalization: wam_runtime::normalizer::NormMode,
    /// As the action head's.
    #[serde(default)]
    pub stepwise_action_norm: bool,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub threads: Option<usize>,
}

impl MotConfig {
    /// Every dimension at least 1, and the hub's layers, heads and head_dim as they are.
    pub fn check_table(&self, kv: &KvShape) -> Result<(), String> {
        MotExpert::check(&self.expert(), kv)
    }

    /// The expert's sizes and sampler.
    pub fn expert(&self) -> ExpertConfig {
        expert_config!(self)
    }
}

/// The MoT head: the expert behind its table, its statistics and its seeded noise. It
/// dereferences to its [`MotExpert`].
pub type MotHead = SamplingHead<MotConfig, MotExpert>;

crate::sampling_table!(MotConfig);

impl MotHead {
    /// Builds the head from its table, weights and the hub's KV shape.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: MotConfig,
        kv: KvShape,
        threads: usize,
    ) -> Result<Self, HeadLoadError> {
        let expert = MotExpert::load(w, cfg.expert(), kv, threads)?;
        SamplingHead::new(cfg, expert)
    }
}

crate::head_table!(MotConfig, |cfg, base| {
    cfg.stats = cfg.stats.take().map(|p| base.join(p));
});

/// Builds a MoT head from its `[heads.NAME]` table.
pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<MotHead, HeadBuildError> {
    construct(entry, kv, |w, cfg, kv, threads| {
        MotHead::load(w, cfg, kv, threads)
    })
}

impl SampledExpert for MotExpert {
    const KIND: &'static str = "mot";

    fn hub(&self) -> &KvShape {
        MotExpert::hub(self)
    }

    fn run(&mut self, kv: &KvCache<'_>, noise: &[f32], chunk: &mut [f32]) {
        MotExpert::run(self, kv, noise, chunk)
    }

    /// The whole payload: the MoT expert reads the text context beside K and V.
    fn bytes_read(kv: &KvCacheView<'_>) -> u64 {
        kv.payload().bytes() as u64
    }
}
