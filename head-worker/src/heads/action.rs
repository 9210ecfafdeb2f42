//! `kind = "action"`: the Faster-WAM action head (docs/design.md §5.3, §13). One DiT block per head
//! layer whose self-attention is mixed-context over `[k; K_j]`, `[v; V_j]`, the hub's cache read
//! through the head's `readout`: the released Lite KV-Fusion (default), the final layer, or the
//! paper's full KV-Fusion ([`crate::lite`], [`crate::dock`]); with `action_text_cross_attn` a
//! cross-attention over `text_embedding(C)` of the cache's context section; 10-step shift-5
//! Euler flow matching over a horizon of 32 actions. Docking runs once per frame; every step
//! reuses the fused K, V.
//!
//! Upstream: the authors' `ActionDiT` blocks (`src/fasterwam/models/wan22/action_dit.py`) and
//! readouts (`mot_decoupled.py`, `fasterwam_decoupled.py`), and their sampler
//! (`fastwam_decoupled.py`, `infer_action`): at bf16 precision the timesteps and the step
//! deltas are rounded to bf16 as their bf16 runtime feeds them.
//!
//! Output: `[H, action_dim]` normalized actions, or `[2, H, action_dim]` (normalized, then
//! denormalized) when dataset statistics are configured.

use crate::construct::construct;
use crate::fusion::{Dock, DockConfig, Fusion};
use crate::head::HeadLoadError;
use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::flow::{frame_noise, step_modulations_at, NoiseSource};
use crate::heads::text_context::TextContext;
use crate::lite_fusion::{
    lifted_action_rope, ActionDock, CameraLayout, FileOptions, KeyAggregationOrder, LiteDock,
    ModelOptions, PositionInterface, Readout,
};
use checkpoint::{WeightError, WeightSource};
use kernels::attention::{attention_packed, AttentionScratch, KvSegment, PackedKv};
use kernels::rope::RopeTable;
use kernels::Par;
use models::block::{BlockContext, BlockScratch, DitBlock, Modulation};
use models::modules::TimeEmbedding;
use models::Linear;
use serde::Deserialize;
use shm_types::{KvCacheView, KvShape, OutputStatus};
use std::path::PathBuf;
use wam_runtime::config::HeadEntry;
use wam_runtime::normalizer::{DatasetStats, NormMode, Normalizer};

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
        crate::construct::at_least_one(&[
            ("dim", self.dim),
            ("ffn_dim", self.ffn_dim),
            ("num_heads", self.num_heads),
            ("head_dim", self.head_dim),
            ("num_layers", self.num_layers),
            ("action_dim", self.action_dim),
            ("horizon", self.horizon),
            ("freq_dim", self.freq_dim),
            ("steps", self.steps),
        ])?;
        if !self.head_dim.is_multiple_of(2) {
            return Err(format!(
                "head_dim = {}: must be even (RoPE pairs)",
                self.head_dim
            ));
        }
        Ok(())
    }
}

/// The action head's statistics (`stats`, `normalization`, `stepwise_action_norm`): the
/// published dataset statistics' `action` field (docs/design.md §12), global or one row per horizon step.
pub fn action_normalizer(
    path: &std::path::Path,
    mode: NormMode,
    stepwise: bool,
    action_dim: usize,
    horizon: usize,
) -> Result<Normalizer, String> {
    DatasetStats::load(path)
        .and_then(|s| s.normalizer("action", mode, action_dim, stepwise.then_some(horizon)))
        .map_err(|e| e.to_string())
}

/// With statistics, the second half of `out` (`[2, H, A]`) is the first half denormalized.
pub fn denormalize_half(stats: Option<&Normalizer>, out: &mut [f32]) {
    if let Some(stats) = stats {
        let (normalized, units) = out.split_at_mut(out.len() / 2);
        stats.denormalize(normalized, units);
    }
}

pub use crate::heads::flow::sigmas;

/// The sampler's timesteps `τ_k = 1000·σ_k` and Euler deltas `σ_{k+1} − σ_k`, k = 0..N−1; at
/// bf16 precision each rounded to bf16 (from their f32 values), as the authors' bf16 runtime
/// casts them to the latent's dtype (docs/design.md §13: 1000, 980, 952, 920, 884, 832, 768, 680, 556,
/// 358 for N = 10).
pub fn schedule(steps: usize, shift: f64, bf16: bool) -> (Vec<f64>, Vec<f32>) {
    let s = sigmas(steps, shift);
    let round = |x: f32| {
        if bf16 {
            kernels::bf16::from_bf16(kernels::bf16::to_bf16(x))
        } else {
            x
        }
    };
    let taus = s[..steps]
        .iter()
        .map(|&x| {
            if bf16 {
                f64::from(round((1000.0 * x) as f32))
            } else {
                1000.0 * x
            }
        })
        .collect();
    let deltas = (0..steps)
        .map(|k| {
            if bf16 {
                round(s[k + 1] as f32 - s[k] as f32)
            } else {
                (s[k + 1] - s[k]) as f32
            }
        })
        .collect();
    (taus, deltas)
}

/// One action DiT block: mixed-context self-attention and an FFN, 6-way modulation (a
/// [`DitBlock`] without cross-attention).
pub type ActionBlock = DitBlock;

struct Scratch {
    x: Vec<f32>,
    a: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    vel: Vec<f32>,
    block: BlockScratch,
    attention: AttentionScratch,
    /// Per block: `[k; K̃_j]`, `[v; Ṽ_j]` packed for the attention kernel; the video keys are
    /// packed once per frame ([`ActionHead::sample`]), the action keys every step.
    keys: Vec<PackedKv>,
}

/// The Faster-WAM action head.
pub struct ActionHead {
    pub cfg: ActionConfig,
    /// The options it runs (the table's and the checkpoint's `model_options`).
    pub options: ModelOptions,
    pub dock: ActionDock,
    /// With `action_text_cross_attn`: the context of every block's cross-attention.
    text: Option<TextContext>,
    pub action_encoder: Linear,
    pub time: TimeEmbedding,
    pub blocks: Vec<ActionBlock>,
    pub head: Linear,
    pub stats: Option<Normalizer>,
    /// Per step k, per block: `modulation + t_mod(τ_k)`, computed once.
    step_mod: Vec<Vec<Vec<f32>>>,
    /// τ_k and the Euler deltas σ_{k+1} − σ_k (bf16-rounded at bf16 precision).
    timesteps: Vec<f64>,
    deltas: Vec<f32>,
    rope_actions: RopeTable,
    /// `[L_a, S_v, D'_a]`: the docking interface's output, reused by every step.
    pub fused_k: Vec<f32>,
    pub fused_v: Vec<f32>,
    kv: KvShape,
    shape: Vec<u32>,
    noise_buf: Vec<f32>,
    sc: Scratch,
    par: Par,
    parallel_heads: bool,
}

impl ActionHead {
    /// Builds the head from its config, weights and the hub's KV shape.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: ActionConfig,
        kv: KvShape,
        threads: usize,
    ) -> Result<Self, HeadLoadError> {
        let (d, width) = (cfg.dim, cfg.num_heads * cfg.head_dim);
        cfg.check_table(&kv).map_err(HeadLoadError::Table)?;
        let file = FileOptions::read(|k| w.metadata_value(k)).map_err(HeadLoadError::Table)?;
        let options = file
            .merge(&cfg.options(), &w.describe())
            .map_err(HeadLoadError::Table)?;
        let row = options.check().map_err(HeadLoadError::Table)?;
        tracing::info!("action head readout: {row} ({options:?})");
        if options.key_aggregation_order == KeyAggregationOrder::FuseThenNormRope && !kv.raw_keys {
            return Err(HeadLoadError::Table(format!(
                "{row} (key_aggregation_order = \"fuse_then_norm_rope\") mixes the hub's keys before their norm and RoPE, and this hub does not publish them: set key_aggregation_order = \"fuse_then_norm_rope\" in the head's table (the hub then publishes them) or [hub] raw_keys = true"
            )));
        }
        let dock = if options.readout == Readout::KvFusion {
            let dock_cfg = DockConfig {
                num_heads: cfg.num_heads,
                head_dim: cfg.head_dim,
                num_layers: cfg.num_layers,
                fusion: cfg.fusion,
                rope_align: cfg.rope_align,
                eps: cfg.eps,
                rope_theta: 10000.0,
            };
            ActionDock::Full(Box::new(Dock::load(w, dock_cfg, kv, threads)?))
        } else {
            // No channel is projected: the action expert attends with the hub's heads.
            if (cfg.num_heads, cfg.head_dim) != (kv.num_heads as usize, kv.head_dim as usize) {
                return Err(HeadLoadError::Table(format!(
                    "readout = {:?} reads the hub's heads as they are: the action head has {} x {}, the hub {} x {} (num_heads x head_dim)",
                    options.readout, cfg.num_heads, cfg.head_dim, kv.num_heads, kv.head_dim
                )));
            }
            ActionDock::Lite(LiteDock::load(
                w,
                &options,
                cfg.num_layers,
                kv,
                (threads, cfg.eps),
            )?)
        };
        let action_encoder = Linear::load(w, "action_encoder", cfg.action_dim, d, true)?;
        let time = TimeEmbedding::load(w, cfg.freq_dim, d)?;
        let cross = options.action_text_cross_attn;
        let blocks = (0..cfg.num_layers)
            .map(|i| ActionBlock::load(w, &format!("blocks.{i}"), (d, width, cfg.ffn_dim), cross))
            .collect::<Result<Vec<_>, WeightError>>()?;
        let head = Linear::load(w, "head", d, cfg.action_dim, true)?;
        let rows = kv.context_rows as usize;
        let text = if cross {
            if rows == 0 {
                return Err(HeadLoadError::Table(
                    "action_text_cross_attn = true needs the cache's context section, and this cache has none (a docked view, or a hub without a context)".into(),
                ));
            }
            Some(TextContext::load(w, &kv, d, width, cfg.num_layers)?)
        } else {
            None
        };
        let bf16 = w.precision() == models::Precision::Bf16;
        let (timesteps, deltas) = schedule(cfg.steps, cfg.shift, bf16);
        let step_mod =
            step_modulations_at(&time, blocks.iter().map(|b| &b.modulation[..]), &timesteps);
        let rope_actions = if options.position_interface == PositionInterface::Lifted3d {
            lifted_action_rope(cfg.horizon, &kv, options.camera_layout)
                .map_err(HeadLoadError::Table)?
        } else {
            let positions: Vec<f64> = (0..cfg.horizon).map(|i| i as f64).collect();
            RopeTable::rope_1d(&positions, cfg.head_dim, 10000.0)
        };
        let (hz, s) = (cfg.horizon, kv.num_tokens() as usize);
        let sc = Scratch {
            x: vec![0.0; hz * cfg.action_dim],
            a: vec![0.0; hz * d],
            k: vec![0.0; hz * width],
            v: vec![0.0; hz * width],
            vel: vec![0.0; hz * cfg.action_dim],
            block: BlockScratch::new(&blocks[0], cfg.num_heads, hz, if cross { rows } else { 0 }),
            attention: AttentionScratch::new(cfg.num_heads, cfg.head_dim, hz, hz + s),
            keys: (0..cfg.num_layers)
                .map(|_| PackedKv::new(cfg.num_heads, cfg.head_dim, hz + s))
                .collect(),
        };
        let fused = dock.fused_len();
        let stats = match &cfg.stats {
            None => None,
            Some(p) => Some(
                action_normalizer(
                    p,
                    cfg.normalization,
                    cfg.stepwise_action_norm,
                    cfg.action_dim,
                    cfg.horizon,
                )
                .map_err(HeadLoadError::Stats)?,
            ),
        };
        let shape = if stats.is_some() {
            vec![2, hz as u32, cfg.action_dim as u32]
        } else {
            vec![hz as u32, cfg.action_dim as u32]
        };
        Ok(Self {
            options,
            dock,
            text,
            action_encoder,
            time,
            blocks,
            head,
            stats,
            step_mod,
            timesteps,
            deltas,
            rope_actions,
            fused_k: vec![0.0; fused],
            fused_v: vec![0.0; fused],
            kv,
            shape,
            noise_buf: vec![0.0; hz * cfg.action_dim],
            sc,
            par: kernels::par(threads),
            parallel_heads: threads > 1,
            cfg,
        })
    }

    /// The N timesteps `τ_k = 1000·σ_k`, k = 0..N−1, as the blocks see them.
    pub fn timesteps(&self) -> Vec<f64> {
        self.timesteps.clone()
    }

    /// The frame's noise `x_0 ~ N(0, I)` `[H, action_dim]` from the head's `noise` source.
    pub fn noise(&self, seq: u64, out: &mut [f32]) {
        frame_noise(self.cfg.noise, self.cfg.seed, seq, out);
    }

    /// The frame's text context (with `action_text_cross_attn`).
    fn prepare_context(&mut self, kv: &KvCacheView<'_>) {
        if let Some(t) = &mut self.text {
            t.prepare(kv, &self.blocks, self.cfg.eps, self.par);
        }
    }

    /// `v(x, τ_k)` into `sc.vel`, from `sc.x` and the fused cache (packed into `sc.keys`).
    fn velocity(&mut self, step: usize) {
        let cfg = &self.cfg;
        let (d, width, hz) = (cfg.dim, cfg.num_heads * cfg.head_dim, cfg.horizon);
        let sc = &mut self.sc;
        let par = self.parallel_heads;
        let cx = BlockContext {
            eps: cfg.eps,
            heads: cfg.num_heads,
            rope: &self.rope_actions,
            par: self.par,
        };
        self.action_encoder.forward(&sc.x, hz, &mut sc.a, self.par);
        for (j, b) in self.blocks.iter().enumerate() {
            let m = Modulation::split(&self.step_mod[step][j], d);
            let blk = &mut sc.block;
            b.pre_attention(&sc.a, hz, &m, &cx, blk, (&mut sc.k, &mut sc.v), true, None);
            // Mixed-context attention over [k; K̃_j] and [v; Ṽ_j] (K̃_j, Ṽ_j packed by `sample`).
            let own = KvSegment {
                k: &sc.k,
                v: &sc.v,
                rows: hz,
                stride: width,
            };
            sc.keys[j].write(0, &own, par);
            attention_packed(
                &blk.q,
                hz,
                width,
                &sc.keys[j],
                &mut blk.attn,
                &mut sc.attention,
                par,
            );
            let context = self.text.as_ref().map(|t| t.block(j));
            b.post_attention(&mut sc.a, hz, &m, &cx, blk, context);
        }
        self.head.forward(&sc.a, hz, &mut sc.vel, self.par);
    }

    /// The Euler sampler from `noise`: `x ← x + v(x, τ_k)·(σ_{k+1} − σ_k)`; writes `[H, action_dim]`.
    pub fn sample(&mut self, noise: &[f32], actions: &mut [f32]) {
        kernels::on_pool(|| self.sample_on_pool(noise, actions));
    }

    fn sample_on_pool(&mut self, noise: &[f32], actions: &mut [f32]) {
        let (hz, width, s) = (
            self.cfg.horizon,
            self.cfg.num_heads * self.cfg.head_dim,
            self.dock.tokens(),
        );
        // The fused video keys and values stay fixed over the steps: packed once, after the
        // action keys (rows hz..hz + S_v of every block's attention).
        for (j, keys) in self.sc.keys.iter_mut().enumerate() {
            let video = KvSegment {
                k: &self.fused_k[j * s * width..(j + 1) * s * width],
                v: &self.fused_v[j * s * width..(j + 1) * s * width],
                rows: s,
                stride: width,
            };
            keys.write(hz, &video, self.parallel_heads);
        }
        self.sc.x.copy_from_slice(noise);
        for k in 0..self.cfg.steps {
            self.velocity(k);
            let dt = self.deltas[k];
            for (x, v) in self.sc.x.iter_mut().zip(&self.sc.vel) {
                *x += v * dt;
            }
        }
        actions[..self.sc.x.len()].copy_from_slice(&self.sc.x);
    }

    /// Docking, then sampling from `noise`: the whole head on one frame.
    pub fn run(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        kernels::on_pool(|| self.run_on_pool(kv, noise, actions));
    }

    fn run_on_pool(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        let (mut fk, mut fv) = (
            std::mem::take(&mut self.fused_k),
            std::mem::take(&mut self.fused_v),
        );
        self.dock.fuse(kv, &mut fk, &mut fv);
        self.fused_k = fk;
        self.fused_v = fv;
        self.prepare_context(kv);
        self.sample_on_pool(noise, actions);
    }

    /// FLOPs of the N denoising steps.
    pub fn flops_denoise(&self) -> f64 {
        let c = &self.cfg;
        let (hz, d) = (c.horizon as f64, c.dim as f64);
        let keys = c.horizon + self.dock.tokens();
        let per_block: f64 = self
            .blocks
            .iter()
            .map(|b| b.flops(c.horizon, keys, 0, c.num_heads))
            .sum();
        let per_step = 2.0 * hz * c.action_dim as f64 * d * 2.0 + per_block;
        c.steps as f64 * per_step
    }

    /// The output of frame `seq` from already fused K̃, Ṽ (a docked view read back): its noise,
    /// the sampler, the denormalized half.
    fn sample_from_fused(&mut self, seq: u64, out: &mut [f32]) {
        let n = self.cfg.horizon * self.cfg.action_dim;
        let mut noise = std::mem::take(&mut self.noise_buf);
        self.noise(seq, &mut noise);
        self.sample(&noise, &mut out[..n]);
        self.noise_buf = noise;
        self.denormalize_into(out);
    }

    /// With statistics, the second half of `out` is the first half denormalized.
    fn denormalize_into(&self, out: &mut [f32]) {
        denormalize_half(self.stats.as_ref(), &mut out[..self.output_values()]);
    }

    pub fn output_values(&self) -> usize {
        self.shape.iter().map(|&d| d as usize).product()
    }
}

crate::head_table!(
    ActionConfig,
    |cfg, base| {
        cfg.stats = cfg.stats.take().map(|p| base.join(p));
    },
    complete = complete_table
);

/// The action expert's sizes as its tensors' shapes give them (docs/design.md §13): `dim` and
/// `action_dim` from `action_encoder.weight [dim, action_dim]`, `ffn_dim` from
/// `blocks.0.ffn.0.weight`, `freq_dim` from `time_embedding.0.weight`, `num_layers` from the
/// `blocks.N`, and the attention's width from `blocks.0.self_attn.q.weight`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExpertDims {
    pub dim: usize,
    pub ffn_dim: usize,
    pub action_dim: usize,
    pub freq_dim: usize,
    pub num_layers: usize,
    /// num_heads · head_dim.
    pub width: usize,
}

impl ExpertDims {
    /// The sizes of the action expert in `c` (its ActionDiT names after `prefix`: `""`, or a
    /// Faster-WAM checkpoint's `mot.mixtures.action.`), or an error naming the tensor that is
    /// missing or of too few axes.
    pub fn of(c: &checkpoint::Checkpoint, prefix: &str) -> Result<Self, String> {
        let axis = |name: &str, i: usize| -> Result<usize, String> {
            let name = format!("{prefix}{name}");
            let name = name.as_str();
            let shape = c.shape(name).ok_or_else(|| {
                format!(
                    "{}: no tensor {name:?} to take the action head's dims from",
                    c.describe_sources()
                )
            })?;
            shape.get(i).copied().ok_or_else(|| {
                format!(
                    "{}: tensor {name:?} has shape {shape:?}, no axis {i}",
                    c.describe_sources()
                )
            })
        };
        let num_layers =
            checkpoint::published::count_blocks(c, prefix).map_err(|e| e.to_string())?;
        Ok(Self {
            dim: axis("action_encoder.weight", 0)?,
            action_dim: axis("action_encoder.weight", 1)?,
            ffn_dim: axis("blocks.0.ffn.0.weight", 0)?,
            freq_dim: axis("time_embedding.0.weight", 1)?,
            num_layers,
            width: axis("blocks.0.self_attn.q.weight", 0)?,
        })
    }
}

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

impl DockedHead for ActionHead {
    fn kind(&self) -> &'static str {
        "action"
    }

    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }

    fn output_shape(&self) -> &[u32] {
        &self.shape
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        let n = self.cfg.horizon * self.cfg.action_dim;
        let mut noise = std::mem::take(&mut self.noise_buf);
        self.noise(kv.header.seq, &mut noise);
        self.run(kv, &noise, &mut out[..n]);
        self.noise_buf = noise;
        self.denormalize_into(out);
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: kv.kv_bytes(),
        })
    }

    crate::docks_at_hub!(|h, seq, out| h.sample_from_fused(seq, out));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_bf16_the_timesteps_are_the_authors() {
        let (taus, deltas) = schedule(10, 5.0, true);
        assert_eq!(
            taus,
            [1000.0, 980.0, 952.0, 920.0, 884.0, 832.0, 768.0, 680.0, 556.0, 358.0]
        );
        let s = sigmas(10, 5.0);
        for (k, d) in deltas.iter().enumerate() {
            let exact = (s[k + 1] - s[k]) as f32;
            assert_eq!(
                *d,
                kernels::bf16::from_bf16(kernels::bf16::to_bf16(exact)),
                "step {k}"
            );
        }
        let (taus, _) = schedule(10, 5.0, false);
        assert!((taus[1] - 978.26).abs() < 0.01, "{}", taus[1]);
    }

    #[test]
    fn the_ten_timesteps_of_the_design() {
        let want = [
            1000.0, 978.26, 952.38, 921.05, 882.35, 833.33, 769.23, 681.82, 555.56, 357.14,
        ];
        let s = sigmas(10, 5.0);
        assert_eq!(s.len(), 11);
        assert_eq!(s[10], 0.0);
        for (k, w) in want.iter().enumerate() {
            assert!(
                (1000.0 * s[k] - w).abs() < 0.005,
                "step {k}: {} vs {w}",
                1000.0 * s[k]
            );
        }
    }
}
