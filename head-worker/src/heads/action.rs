//! `kind = "action"`: the Faster-WAM action head: [`models::action::ActionExpert`] behind its
//! `[heads.NAME]` table (docs/design.md §5.3, §7, §13). The head adds what a process needs
//! around the expert: the table's keys, each frame's noise, the dataset statistics and the
//! output's denormalized half.
//!
//! Output: `[H, action_dim]` normalized actions, or `[2, H, action_dim]` (normalized, then
//! denormalized) when dataset statistics are configured.

use crate::construct::construct;
use crate::head::{HeadBuildError, HeadLoadError};
use crate::heads::sampling::{SampledExpert, SamplingHead, SplitSampling};
use checkpoint::WeightSource;
use models::action::{ActionExpert, Docking};
use models::expert::{ExpertConfig, ExpertDims};
use models::flow::NoiseSource;
use models::fusion::full::Fusion;
use models::fusion::lite::{
    CameraLayout, FileOptions, KeyAggregationOrder, PositionInterface, Readout,
};
use models::fusion::SplitDocking;
use serde::Deserialize;
use shm_types::{KvCache, KvCacheView, KvShape};
use std::path::PathBuf;
use wam_runtime::config::HeadEntry;
use wam_runtime::normalizer::NormMode;

/// `[heads.NAME]` of an action head: the keys of docs/design.md §7, plus where its weights, statistics
/// and noise seed come from.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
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
    /// `lite_kv_fusion` (default, the released Faster-WAM), `final_layer`, or `kv_fusion` (the
    /// paper's full form, with `fusion` and `rope_align`). Unset: the checkpoint's
    /// `model_options`, else the default; set and contradicting the checkpoint: an error.
    #[serde(default)]
    pub readout: Option<Readout>,
    /// `norm_rope_then_fuse` (default) or `fuse_then_norm_rope`.
    #[serde(default)]
    pub key_aggregation_order: Option<KeyAggregationOrder>,
    /// `retracted_1d` (default), `native_3d` or `lifted_3d`.
    #[serde(default)]
    pub position_interface: Option<PositionInterface>,
    /// A cross-attention over the context in every block (default false).
    #[serde(default)]
    pub action_text_cross_attn: Option<bool>,
    /// `horizontal` (default), `libero`, `robotwin` or `center`.
    #[serde(default)]
    pub camera_layout: Option<CameraLayout>,
    /// `readout = "kv_fusion"` only: `kv_fusion` or the paper's `final_layer` ablation.
    #[serde(default)]
    pub fusion: Fusion,
    /// `readout = "kv_fusion"` only: undo the 3D RoPE and re-rotate in 1D.
    #[serde(default = "yes")]
    pub rope_align: bool,
    /// `seeded` (default: per frame from `seed` and the frame sequence) or `torch` (the
    /// authors' `torch.randn` from `seed`, the same every frame).
    #[serde(default)]
    pub noise: NoiseSource,
    /// Safetensors checkpoint (relative to the pipeline file); unset: seeded init.
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// The published dataset statistics (`dataset_stats.json`, docs/design.md §12): the output then
    /// holds the normalized chunk and the chunk in dataset units.
    #[serde(default)]
    pub stats: Option<PathBuf>,
    /// How `stats` normalizes the actions: `"min/max"` (LIBERO), `"q01/q99"`, `"z-score"`
    /// (RoboTwin) or a constant range `"a/b"`.
    #[serde(default)]
    pub normalization: NormMode,
    /// The stepwise statistics, one row per horizon step (their `use_stepwise_action_norm`).
    #[serde(default)]
    pub stepwise_action_norm: bool,
    /// Seeds the init (without weights) and, with the frame sequence number, the noise.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub threads: Option<usize>,
}

fn yes() -> bool {
    true
}

impl ActionConfig {
    /// The model options the table sets (unset keys `None`).
    pub fn options(&self) -> FileOptions {
        FileOptions {
            readout: self.readout,
            key_aggregation_order: self.key_aggregation_order,
            position_interface: self.position_interface,
            action_text_cross_attn: self.action_text_cross_attn,
            camera_layout: self.camera_layout,
        }
    }

    /// Every dimension at least 1, `head_dim` even (RoPE pairs).
    pub fn check_table(&self, _kv: &KvShape) -> Result<(), String> {
        self.expert().check()
    }

    /// The expert's sizes and sampler.
    pub fn expert(&self) -> ExpertConfig {
        expert_config!(self)
    }

    /// The docking the table asks for.
    pub fn docking(&self) -> Docking {
        Docking {
            options: self.options(),
            fusion: self.fusion,
            rope_align: self.rope_align,
        }
    }
}

/// The Faster-WAM action head: the expert behind its table, its statistics and its noise. It
/// dereferences to its [`ActionExpert`].
pub type ActionHead = SamplingHead<ActionConfig, ActionExpert>;

crate::sampling_table!(ActionConfig, noise = |t| t.noise);

impl ActionHead {
    /// Builds the head from its table, weights and the hub's KV shape.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: ActionConfig,
        kv: KvShape,
        threads: usize,
    ) -> Result<Self, HeadLoadError> {
        let expert = ActionExpert::load(w, cfg.expert(), &cfg.docking(), kv, threads)?;
        SamplingHead::new(cfg, expert)
    }
}

/// The [`ExpertConfig`] of a table with the expert's keys (the action and MoT heads' tables).
#[macro_export]
macro_rules! expert_config {
    ($t:expr) => {
        models::expert::ExpertConfig {
            dim: $t.dim,
            ffn_dim: $t.ffn_dim,
            num_heads: $t.num_heads,
            head_dim: $t.head_dim,
            num_layers: $t.num_layers,
            action_dim: $t.action_dim,
            horizon: $t.horizon,
            freq_dim: $t.freq_dim,
            eps: $t.eps,
            steps: $t.steps,
            shift: $t.shift,
        }
    };
}
pub use expert_config;

crate::head_table!(
    ActionConfig,
    |cfg, base| {
        cfg.stats = cfg.stats.take().map(|p| base.join(p));
    },
    complete = complete_table
);

/// The dims an action head table leaves out, from its `weights` (docs/design.md §13: the released
/// expert attends with the hub's heads, so `num_heads` and `head_dim` are the hub's where its
/// attention is as wide); `horizon`, `steps`, `shift` and `eps` are not in the shapes and take
/// docs/design.md §7's 32, 10, 5.0 and 1e-6. A table without weights is left as it is.
fn complete_table(
    table: &mut toml::Table,
    base_dir: &std::path::Path,
    kv: &KvShape,
) -> Result<(), String> {
    const DIMS: [&str; 7] = [
        "dim",
        "ffn_dim",
        "num_heads",
        "head_dim",
        "num_layers",
        "action_dim",
        "freq_dim",
    ];
    let Some(weights) = table.get("weights").and_then(toml::Value::as_str) else {
        return Ok(());
    };
    if DIMS.iter().all(|k| table.contains_key(*k)) {
        return Ok(());
    }
    let path = base_dir.join(weights);
    let c = checkpoint::published::open_action_expert(&path).map_err(|e| e.to_string())?;
    let dims = ExpertDims::of(&c, "")?;
    let (hub_heads, hub_head_dim) = (kv.num_heads as usize, kv.head_dim as usize);
    let heads_missing = !table.contains_key("num_heads") || !table.contains_key("head_dim");
    if heads_missing && dims.width != hub_heads * hub_head_dim {
        return Err(format!(
            "{}: the action expert's attention is {} wide (blocks.0.self_attn.q.weight), the hub's {hub_heads} x {hub_head_dim}: give num_heads and head_dim",
            path.display(),
            dims.width
        ));
    }
    let int = |v: usize| toml::Value::Integer(v as i64);
    for (key, value) in [
        ("dim", int(dims.dim)),
        ("ffn_dim", int(dims.ffn_dim)),
        ("num_heads", int(hub_heads)),
        ("head_dim", int(hub_head_dim)),
        ("num_layers", int(dims.num_layers)),
        ("action_dim", int(dims.action_dim)),
        ("freq_dim", int(dims.freq_dim)),
        ("horizon", int(32)),
        ("steps", int(10)),
        ("shift", toml::Value::Float(5.0)),
        ("eps", toml::Value::Float(1e-6)),
    ] {
        table.entry(key).or_insert(value);
    }
    Ok(())
}

/// Builds an action head from its `[heads.NAME]` table.
pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<ActionHead, HeadBuildError> {
    construct(entry, kv, |w, cfg, kv, threads| {
        ActionHead::load(w, cfg, kv, threads)
    })
}

impl SampledExpert for ActionExpert {
    const KIND: &'static str = "action";

    fn hub(&self) -> &KvShape {
        ActionExpert::hub(self)
    }

    fn run(&mut self, kv: &KvCache<'_>, noise: &[f32], chunk: &mut [f32]) {
        ActionExpert::run(self, kv, noise, chunk)
    }

    fn bytes_read(kv: &KvCacheView<'_>) -> u64 {
        kv.kv_bytes()
    }

    fn docked_shape(&self) -> Option<KvShape> {
        Some(SplitDocking::docked_shape(self))
    }

    fn split(&mut self) -> Option<&mut dyn SplitSampling> {
        Some(self)
    }
}

impl SplitSampling for ActionExpert {
    fn sample(&mut self, noise: &[f32], chunk: &mut [f32]) {
        ActionExpert::sample(self, noise, chunk)
    }
}
