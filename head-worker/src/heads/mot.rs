//! `kind = "mot"`: Fast-WAM's MoT action expert (docs/design.md §5.4), the baseline the DoT action head is
//! measured against. L_a = L_v blocks with the hub's heads and head_dim; block i is a Wan block on
//! the action tokens with its own cross-attention over `text_embedding(C)` of the raw context
//! section, and its self-attention is mixed-context over `[k_action; K̂_i]`, `[v_action; V_i]`:
//! hub layer i's cached keys used as they are (still 3D-rotated), read in place from shared
//! memory at every denoising step. Same sampler, action_encoder, time embedding and plain head as
//! the action head; weights under Fast-WAM's ActionDiT names.
//!
//! Upstream: Fast-WAM's `MoT.forward_action_with_video_cache` (`src/fastwam/models/wan22/mot.py`)
//! over the `ActionDiT` expert (`src/fastwam/models/wan22/action_dit.py`).

use crate::construct::construct;
use crate::head::{DockedHead, HeadBuildError, HeadError, HeadLoadError, HeadOutcome};
use checkpoint::WeightSource;
use kernels::attention::{attention, AttentionScratch, KvSegment};
use kernels::rope::RopeTable;
use kernels::Par;
use models::block::{BlockContext, BlockScratch, DitBlock, Modulation};
use models::flow::{euler_step, seeded_noise, sigmas, step_modulations};
use models::modules::TimeEmbedding;
use models::text_context::TextContext;
use models::Linear;
use serde::Deserialize;
use shm_types::{KvCacheView, KvShape, OutputStatus};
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
        crate::construct::at_least_one(&[
            ("dim", self.dim),
            ("ffn_dim", self.ffn_dim),
            ("action_dim", self.action_dim),
            ("horizon", self.horizon),
            ("freq_dim", self.freq_dim),
            ("steps", self.steps),
        ])?;
        if self.num_heads != kv.num_heads as usize
            || self.head_dim != kv.head_dim as usize
            || self.num_layers != kv.num_layers as usize
        {
            return Err(format!(
                "a MoT head uses the hub's layers, heads and head_dim as they are: it has {} x {} x {}, the hub {} x {} x {}",
                self.num_layers, self.num_heads, self.head_dim, kv.num_layers, kv.num_heads, kv.head_dim
            ));
        }
        Ok(())
    }
}

/// One MoT block: self-attention mixed with hub layer i, cross-attention over the context, FFN
/// (the Wan block's weights at the hub's attention width).
pub type MotBlock = DitBlock;

struct Scratch {
    x: Vec<f32>,
    a: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    vel: Vec<f32>,
    block: BlockScratch,
    self_scratch: AttentionScratch,
    /// One hub layer's K and V `[S_v, D'_v]` widened to f32, for a bf16 cache (an f32 cache is
    /// read where it lies).
    hub_k: Vec<f32>,
    hub_v: Vec<f32>,
}

pub struct MotHead {
    pub cfg: MotConfig,
    pub action_encoder: Linear,
    pub time: TimeEmbedding,
    /// `text_embedding` and, per frame, every block's cross-attention K (normed) and V.
    pub text: TextContext,
    pub blocks: Vec<MotBlock>,
    pub head: Linear,
    step_mod: Vec<Vec<Vec<f32>>>,
    sigmas: Vec<f64>,
    rope_actions: RopeTable,
    noise_buf: Vec<f32>,
    kv: KvShape,
    stats: Option<wam_runtime::normalizer::Normalizer>,
    shape: Vec<u32>,
    sc: Scratch,
    par: Par,
    parallel_heads: bool,
}

impl MotHead {
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: MotConfig,
        kv: KvShape,
        threads: usize,
    ) -> Result<Self, HeadLoadError> {
        let (d, width) = (cfg.dim, cfg.num_heads * cfg.head_dim);
        cfg.check_table(&kv).map_err(HeadLoadError::Table)?;
        let stats = match &cfg.stats {
            None => None,
            Some(p) => Some(
                super::action::action_normalizer(
                    p,
                    cfg.normalization,
                    cfg.stepwise_action_norm,
                    cfg.action_dim,
                    cfg.horizon,
                )
                .map_err(HeadLoadError::Stats)?,
            ),
        };
        let action_encoder = Linear::load(w, "action_encoder", cfg.action_dim, d, true)?;
        let time = TimeEmbedding::load(w, cfg.freq_dim, d)?;
        let text = TextContext::load(w, &kv, d, width, cfg.num_layers)?;
        let blocks = (0..cfg.num_layers)
            .map(|i| MotBlock::load(w, &format!("blocks.{i}"), (d, width, cfg.ffn_dim), true))
            .collect::<Result<Vec<_>, _>>()?;
        let head = Linear::load(w, "head", d, cfg.action_dim, true)?;
        let sigmas = sigmas(cfg.steps, cfg.shift);
        let step_mod = step_modulations(&time, blocks.iter().map(|b| &b.modulation[..]), &sigmas);
        let positions: Vec<f64> = (0..cfg.horizon).map(|i| i as f64).collect();
        let rope_actions = RopeTable::rope_1d(&positions, cfg.head_dim, 10000.0);
        let (hz, s, rows) = (
            cfg.horizon,
            kv.num_tokens() as usize,
            kv.context_rows as usize,
        );
        let sc = Scratch {
            x: vec![0.0; hz * cfg.action_dim],
            a: vec![0.0; hz * d],
            k: vec![0.0; hz * width],
            v: vec![0.0; hz * width],
            vel: vec![0.0; hz * cfg.action_dim],
            block: BlockScratch::new(&blocks[0], cfg.num_heads, hz, rows),
            self_scratch: AttentionScratch::new(cfg.num_heads, cfg.head_dim, hz, hz + s),
            hub_k: vec![0.0; s * width],
            hub_v: vec![0.0; s * width],
        };
        Ok(Self {
            action_encoder,
            time,
            text,
            blocks,
            head,
            step_mod,
            sigmas,
            rope_actions,
            noise_buf: vec![0.0; hz * cfg.action_dim],
            kv,
            shape: if stats.is_some() {
                vec![2, hz as u32, cfg.action_dim as u32]
            } else {
                vec![hz as u32, cfg.action_dim as u32]
            },
            stats,
            sc,
            par: kernels::par(threads),
            parallel_heads: threads > 1,
            cfg,
        })
    }

    /// The frame's noise, seeded from (seed, frame sequence) like the action head's.
    pub fn noise(&self, seq: u64, out: &mut [f32]) {
        seeded_noise(self.cfg.seed, seq, out);
    }

    /// `text_embedding(C)` of the raw context section, then every block's cross K (normed) and V.
    fn prepare_context(&mut self, kv: &KvCacheView<'_>) {
        self.text.prepare(kv, &self.blocks, self.cfg.eps, self.par);
    }

    fn velocity(&mut self, step: usize, kv: &KvCacheView<'_>) {
        let cfg = &self.cfg;
        let (d, width, hz) = (cfg.dim, cfg.num_heads * cfg.head_dim, cfg.horizon);
        let s = kv.layout.num_tokens;
        let sc = &mut self.sc;
        let cx = BlockContext {
            eps: cfg.eps,
            heads: cfg.num_heads,
            rope: &self.rope_actions,
            par: self.par,
        };
        self.action_encoder.forward(&sc.x, hz, &mut sc.a, self.par);
        for (i, b) in self.blocks.iter().enumerate() {
            let m = Modulation::split(&self.step_mod[step][i], d);
            let blk = &mut sc.block;
            b.pre_attention(&sc.a, hz, &m, &cx, blk, (&mut sc.k, &mut sc.v), true, None);
            // Hub layer i's K̂ and V, as they are, where they lie in shared memory (f32), or
            // widened into the one-layer scratch (bf16: the attention's products read f32).
            let hub_k = kv.k(i).as_f32_or_widen(&mut sc.hub_k);
            let hub_v = kv.v(i).as_f32_or_widen(&mut sc.hub_v);
            let segs = [
                KvSegment {
                    k: &sc.k,
                    v: &sc.v,
                    rows: hz,
                    stride: width,
                },
                KvSegment {
                    k: hub_k,
                    v: hub_v,
                    rows: s,
                    stride: width,
                },
            ];
            attention(
                &blk.q,
                hz,
                width,
                &segs,
                &mut blk.attn,
                &mut sc.self_scratch,
                self.parallel_heads,
            );
            b.post_attention(&mut sc.a, hz, &m, &cx, blk, Some(self.text.block(i)));
        }
        self.head.forward(&sc.a, hz, &mut sc.vel, self.par);
    }

    /// The whole head on one frame from `noise`: context, then the Euler sampler.
    pub fn run(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        kernels::on_pool(|| self.run_on_pool(kv, noise, actions));
    }

    fn run_on_pool(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        self.prepare_context(kv);
        self.sc.x.copy_from_slice(noise);
        for k in 0..self.cfg.steps {
            self.velocity(k, kv);
            euler_step(
                &mut self.sc.x,
                &self.sc.vel,
                self.sigmas[k],
                self.sigmas[k + 1],
            );
        }
        actions[..self.sc.x.len()].copy_from_slice(&self.sc.x);
    }

    /// FLOPs of one frame: the context's cross K/V, then N steps of L_v blocks.
    pub fn flops(&self) -> f64 {
        let c = &self.cfg;
        let (hz, d, w) = (
            c.horizon as f64,
            c.dim as f64,
            (c.num_heads * c.head_dim) as f64,
        );
        let (s, rows) = (self.kv.num_tokens() as usize, self.kv.context_rows as usize);
        let td = self.kv.text_dim as f64;
        let ctx = 2.0 * rows as f64 * (td * d + d * d)
            + c.num_layers as f64 * 2.0 * 2.0 * rows as f64 * d * w;
        let block = self.blocks[0].flops(c.horizon, c.horizon + s, rows, c.num_heads);
        ctx + c.steps as f64
            * (2.0 * hz * c.action_dim as f64 * d * 2.0 + c.num_layers as f64 * block)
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

impl DockedHead for MotHead {
    fn kind(&self) -> &'static str {
        "mot"
    }

    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }

    fn output_shape(&self) -> &[u32] {
        &self.shape
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        let mut noise = std::mem::take(&mut self.noise_buf);
        self.noise(kv.header.seq, &mut noise);
        let n = self.cfg.horizon * self.cfg.action_dim;
        self.run(kv, &noise, &mut out[..n]);
        self.noise_buf = noise;
        if self.stats.is_some() {
            super::action::denormalize_half(self.stats.as_ref(), &mut out[..2 * n]);
        }
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: kv.payload().bytes() as u64,
        })
    }
}
