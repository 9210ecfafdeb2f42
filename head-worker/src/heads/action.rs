//! `kind = "action"`: the Faster-WAM action head (DESIGN §5.3). One DiT block per head layer
//! (no cross-attention) whose self-attention is mixed-context over `[k; K̃_j]`, `[v; Ṽ_j]`, the
//! fused hub cache of the docking interface; 10-step shift-5 Euler flow matching over a
//! horizon of 32 actions. Docking runs once per frame; every step reuses the fused K̃, Ṽ.
//!
//! Upstream: the Faster-WAM paper's action head (its DoT section); its blocks are Fast-WAM's
//! `ActionDiT` blocks (`src/fastwam/models/wan22/action_dit.py`) without cross-attention, and its
//! sampler Fast-WAM's.
//!
//! Output: `[H, action_dim]` normalized actions, or `[2, H, action_dim]` (normalized, then
//! denormalized) when dataset statistics are configured.

use crate::construct::construct;
use crate::dock::{Dock, DockConfig, Fusion};
use crate::head::HeadLoadError;
use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::flow::{euler_step, seeded_noise, step_modulations};
use dit::attention::{attention_packed, AttentionScratch, KvSegment, PackedKv};
use dit::block::{BlockContext, BlockScratch, DitBlock, Modulation};
use dit::modules::TimeEmbedding;
use dit::rope::RopeTable;
use dit::{Linear, Par, WeightError, WeightSource};
use serde::Deserialize;
use shm_types::{KvCacheView, KvShape, OutputStatus};
use std::path::PathBuf;
use wam_runtime::config::HeadEntry;

/// `[heads.NAME]` of an action head: the keys of DESIGN §7, plus where its weights, statistics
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
    #[serde(default)]
    pub fusion: Fusion,
    #[serde(default = "yes")]
    pub rope_align: bool,
    /// Safetensors checkpoint (relative to the pipeline file); unset: seeded init.
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// Dataset statistics JSON (`{"min": [...], "max": [...]}` or `{"mean": [...], "std": [...]}`).
    #[serde(default)]
    pub stats: Option<PathBuf>,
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

/// Dataset statistics for denormalized actions (Fast-WAM: LIBERO min/max, RoboTwin mean/std).
#[derive(Debug, Clone, PartialEq)]
pub enum ActionStats {
    /// `[-1, 1]` ↔ `[min, max]`, the normalized value clamped to ±5 first.
    MinMax {
        min: Vec<f32>,
        max: Vec<f32>,
    },
    MeanStd {
        mean: Vec<f32>,
        std: Vec<f32>,
    },
}

impl ActionStats {
    /// Reads `{"min", "max"}` or `{"mean", "std"}` (each `[action_dim]`) from a JSON file.
    pub fn load(path: &std::path::Path, action_dim: usize) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read statistics {}: {e}", path.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
        let get = |k: &str| -> Option<Result<Vec<f32>, String>> {
            v.get(k).map(|x| {
                let xs: Vec<f32> = serde_json::from_value(x.clone())
                    .map_err(|e| format!("{}: `{k}`: {e}", path.display()))?;
                if xs.len() == action_dim {
                    Ok(xs)
                } else {
                    Err(format!(
                        "{}: `{k}` has {} values, the head has action_dim {action_dim}",
                        path.display(),
                        xs.len()
                    ))
                }
            })
        };
        match (get("min"), get("max"), get("mean"), get("std")) {
            (Some(min), Some(max), _, _) => Ok(Self::MinMax {
                min: min?,
                max: max?,
            }),
            (_, _, Some(mean), Some(std)) => Ok(Self::MeanStd {
                mean: mean?,
                std: std?,
            }),
            _ => Err(format!(
                "{}: needs `min` and `max`, or `mean` and `std`",
                path.display()
            )),
        }
    }

    /// Normalized → dataset units for action dimension `i`.
    pub fn denormalize(&self, i: usize, x: f32) -> f32 {
        match self {
            Self::MinMax { min, max } => {
                (x.clamp(-5.0, 5.0) + 1.0) * 0.5 * (max[i] - min[i]) + min[i]
            }
            Self::MeanStd { mean, std } => x * std[i] + mean[i],
        }
    }
}

pub use crate::heads::flow::sigmas;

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
    pub dock: Dock,
    pub action_encoder: Linear,
    pub time: TimeEmbedding,
    pub blocks: Vec<ActionBlock>,
    pub head: Linear,
    pub stats: Option<ActionStats>,
    /// Per step k, per block: `modulation + t_mod(τ_k)`, computed once.
    step_mod: Vec<Vec<Vec<f32>>>,
    sigmas: Vec<f64>,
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
        let dock_cfg = DockConfig {
            num_heads: cfg.num_heads,
            head_dim: cfg.head_dim,
            num_layers: cfg.num_layers,
            fusion: cfg.fusion,
            rope_align: cfg.rope_align,
            eps: cfg.eps,
            rope_theta: 10000.0,
        };
        let dock = Dock::load(w, dock_cfg, kv, threads)?;
        let action_encoder = Linear::load(w, "action_encoder", cfg.action_dim, d, true)?;
        let time = TimeEmbedding::load(w, cfg.freq_dim, d)?;
        let blocks = (0..cfg.num_layers)
            .map(|i| ActionBlock::load(w, &format!("blocks.{i}"), (d, width, cfg.ffn_dim), false))
            .collect::<Result<Vec<_>, WeightError>>()?;
        let head = Linear::load(w, "head", d, cfg.action_dim, true)?;
        let sigmas = sigmas(cfg.steps, cfg.shift);
        let step_mod = step_modulations(&time, blocks.iter().map(|b| &b.modulation[..]), &sigmas);
        let positions: Vec<f64> = (0..cfg.horizon).map(|i| i as f64).collect();
        let rope_actions = RopeTable::rope_1d(&positions, cfg.head_dim, 10000.0);
        let (hz, s) = (cfg.horizon, kv.num_tokens() as usize);
        let sc = Scratch {
            x: vec![0.0; hz * cfg.action_dim],
            a: vec![0.0; hz * d],
            k: vec![0.0; hz * width],
            v: vec![0.0; hz * width],
            vel: vec![0.0; hz * cfg.action_dim],
            block: BlockScratch::new(&blocks[0], cfg.num_heads, hz, 0),
            attention: AttentionScratch::new(cfg.num_heads, cfg.head_dim, hz, hz + s),
            keys: (0..cfg.num_layers)
                .map(|_| PackedKv::new(cfg.num_heads, cfg.head_dim, hz + s))
                .collect(),
        };
        let fused = dock.fused_len();
        let stats = match &cfg.stats {
            None => None,
            Some(p) => Some(ActionStats::load(p, cfg.action_dim).map_err(HeadLoadError::Stats)?),
        };
        let shape = if stats.is_some() {
            vec![2, hz as u32, cfg.action_dim as u32]
        } else {
            vec![hz as u32, cfg.action_dim as u32]
        };
        Ok(Self {
            dock,
            action_encoder,
            time,
            blocks,
            head,
            stats,
            step_mod,
            sigmas,
            rope_actions,
            fused_k: vec![0.0; fused],
            fused_v: vec![0.0; fused],
            kv,
            shape,
            noise_buf: vec![0.0; hz * cfg.action_dim],
            sc,
            par: dit::par(threads),
            parallel_heads: threads > 1,
            cfg,
        })
    }

    /// The N timesteps `τ_k = 1000·σ_k`, k = 0..N−1.
    pub fn timesteps(&self) -> Vec<f64> {
        self.sigmas[..self.cfg.steps]
            .iter()
            .map(|s| 1000.0 * s)
            .collect()
    }

    /// The frame's noise `x_0 ~ N(0, I)` `[H, action_dim]`, seeded from (seed, frame sequence).
    pub fn noise(&self, seq: u64, out: &mut [f32]) {
        seeded_noise(self.cfg.seed, seq, out);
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
            b.pre_attention(&sc.a, hz, &m, &cx, blk, (&mut sc.k, &mut sc.v), true);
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
            b.post_attention(&mut sc.a, hz, &m, &cx, blk, None);
        }
        self.head.forward(&sc.a, hz, &mut sc.vel, self.par);
    }

    /// The Euler sampler from `noise`: `x ← x + v(x, τ_k)·(σ_{k+1} − σ_k)`; writes `[H, action_dim]`.
    pub fn sample(&mut self, noise: &[f32], actions: &mut [f32]) {
        dit::on_pool(|| self.sample_on_pool(noise, actions));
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
            euler_step(
                &mut self.sc.x,
                &self.sc.vel,
                self.sigmas[k],
                self.sigmas[k + 1],
            );
        }
        actions[..self.sc.x.len()].copy_from_slice(&self.sc.x);
    }

    /// Docking, then sampling from `noise`: the whole head on one frame.
    pub fn run(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        dit::on_pool(|| self.run_on_pool(kv, noise, actions));
    }

    fn run_on_pool(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        let (mut fk, mut fv) = (
            std::mem::take(&mut self.fused_k),
            std::mem::take(&mut self.fused_v),
        );
        self.dock.fuse(kv, &mut fk, &mut fv);
        self.fused_k = fk;
        self.fused_v = fv;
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
        if let Some(stats) = &self.stats {
            let (n, a) = (self.cfg.horizon * self.cfg.action_dim, self.cfg.action_dim);
            for i in 0..n {
                out[n + i] = stats.denormalize(i % a, out[i]);
            }
        }
    }

    pub fn output_values(&self) -> usize {
        self.shape.iter().map(|&d| d as usize).product()
    }
}

crate::head_table!(ActionConfig, |cfg, base| {
    cfg.stats = cfg.stats.take().map(|p| base.join(p));
});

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

    #[test]
    fn statistics_files_load_and_bad_ones_are_named() {
        let dir = std::env::temp_dir().join(format!("action-stats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("stats.json");
        std::fs::write(&p, r#"{"min": [-1, 0], "max": [1, 4]}"#).unwrap();
        assert_eq!(
            ActionStats::load(&p, 2).unwrap(),
            ActionStats::MinMax {
                min: vec![-1.0, 0.0],
                max: vec![1.0, 4.0]
            }
        );
        std::fs::write(&p, r#"{"mean": [0.5], "std": [2.0]}"#).unwrap();
        assert_eq!(
            ActionStats::load(&p, 1).unwrap(),
            ActionStats::MeanStd {
                mean: vec![0.5],
                std: vec![2.0]
            }
        );
        let e = ActionStats::load(&p, 7).unwrap_err();
        assert!(
            e.contains("`mean` has 1 values") && e.contains("action_dim 7"),
            "{e}"
        );
        std::fs::write(&p, r#"{"q01": [0.0]}"#).unwrap();
        assert!(ActionStats::load(&p, 1)
            .unwrap_err()
            .contains("needs `min` and `max`"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn statistics_denormalize() {
        let mm = ActionStats::MinMax {
            min: vec![-2.0],
            max: vec![2.0],
        };
        assert_eq!(mm.denormalize(0, 0.5), 1.0);
        assert_eq!(mm.denormalize(0, 9.0), mm.denormalize(0, 5.0));
        let ms = ActionStats::MeanStd {
            mean: vec![1.0],
            std: vec![0.5],
        };
        assert_eq!(ms.denormalize(0, 2.0), 2.0);
    }
}
