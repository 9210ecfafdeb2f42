//! `kind = "mot"`: Fast-WAM's MoT action expert (DESIGN §5.4), the baseline the DoT action head is
//! measured against. L_a = L_v blocks with the hub's heads and head_dim; block i is a Wan block on
//! the action tokens with its own cross-attention over `text_embedding(C)` of the raw context
//! section, and its self-attention is mixed-context over `[k_action; K̂_i]`, `[v_action; V_i]`:
//! hub layer i's cached keys used as they are (still 3D-rotated), read in place from shared
//! memory at every denoising step. Same sampler, action_encoder, time embedding and plain head as
//! the action head; weights under Fast-WAM's ActionDiT names.

use crate::head::{open_weights, DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::flow::{euler_step, seeded_noise, sigmas, step_modulations};
use dit::attention::{attention, AttentionScratch, KvSegment};
use dit::modules::{add_gated, TimeEmbedding};
use dit::norm::{layer_norm_affine, layer_norm_modulated, rms_norm_inplace};
use dit::rope::RopeTable;
use dit::{act, Linear, Par, WeightError, WeightSource};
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
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub threads: Option<usize>,
}

/// One MoT block: self-attention mixed with hub layer i, cross-attention over the context, FFN
/// (the Wan block's weights at the hub's attention width).
pub type MotBlock = dit::modules::WanBlockWeights;

struct Scratch {
    x: Vec<f32>,
    a: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    attn: Vec<f32>,
    tmp: Vec<f32>,
    ffn: Vec<f32>,
    vel: Vec<f32>,
    ctx: Vec<f32>,
    ctx_tmp: Vec<f32>,
    self_scratch: AttentionScratch,
    cross_scratch: AttentionScratch,
}

pub struct MotHead {
    pub cfg: MotConfig,
    pub action_encoder: Linear,
    pub time: TimeEmbedding,
    pub text_l0: Linear,
    pub text_l2: Linear,
    pub blocks: Vec<MotBlock>,
    pub head: Linear,
    step_mod: Vec<Vec<Vec<f32>>>,
    sigmas: Vec<f64>,
    rope_actions: RopeTable,
    /// Per block, the cross-attention K (normed) and V of the frame's context `[rows, width]`.
    cross_k: Vec<Vec<f32>>,
    cross_v: Vec<Vec<f32>>,
    noise_buf: Vec<f32>,
    kv: KvShape,
    shape: [u32; 2],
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
    ) -> Result<Self, String> {
        let (d, width) = (cfg.dim, cfg.num_heads * cfg.head_dim);
        if cfg.num_heads != kv.num_heads as usize
            || cfg.head_dim != kv.head_dim as usize
            || cfg.num_layers != kv.num_layers as usize
        {
            return Err(format!(
                "a MoT head uses the hub's layers, heads and head_dim as they are: it has {} x {} x {}, the hub {} x {} x {}",
                cfg.num_layers, cfg.num_heads, cfg.head_dim, kv.num_layers, kv.num_heads, kv.head_dim
            ));
        }
        if cfg.steps == 0 || cfg.horizon == 0 {
            return Err("steps and horizon must be at least 1".into());
        }
        let e = |e: WeightError| e.to_string();
        let action_encoder =
            Linear::load(w, "action_encoder", cfg.action_dim, d, true).map_err(e)?;
        let time = TimeEmbedding::load(w, cfg.freq_dim, d).map_err(e)?;
        let text_dim = kv.text_dim as usize;
        let text_l0 = Linear::load(w, "text_embedding.0", text_dim, d, true).map_err(e)?;
        let text_l2 = Linear::load(w, "text_embedding.2", d, d, true).map_err(e)?;
        let blocks = (0..cfg.num_layers)
            .map(|i| MotBlock::load(w, &format!("blocks.{i}"), d, width, cfg.ffn_dim))
            .collect::<Result<Vec<_>, _>>()
            .map_err(e)?;
        let head = Linear::load(w, "head", d, cfg.action_dim, true).map_err(e)?;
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
            h: vec![0.0; hz * d],
            q: vec![0.0; hz * width],
            k: vec![0.0; hz * width],
            v: vec![0.0; hz * width],
            attn: vec![0.0; hz * width],
            tmp: vec![0.0; hz * d],
            ffn: vec![0.0; hz * cfg.ffn_dim],
            vel: vec![0.0; hz * cfg.action_dim],
            ctx: vec![0.0; rows * d],
            ctx_tmp: vec![0.0; rows * d],
            self_scratch: AttentionScratch::new(cfg.num_heads, cfg.head_dim, hz, hz + s),
            cross_scratch: AttentionScratch::new(cfg.num_heads, cfg.head_dim, hz, rows.max(1)),
        };
        Ok(Self {
            action_encoder,
            time,
            text_l0,
            text_l2,
            cross_k: vec![vec![0.0; rows * width]; cfg.num_layers],
            cross_v: vec![vec![0.0; rows * width]; cfg.num_layers],
            blocks,
            head,
            step_mod,
            sigmas,
            rope_actions,
            noise_buf: vec![0.0; hz * cfg.action_dim],
            kv,
            shape: [hz as u32, cfg.action_dim as u32],
            sc,
            par: dit::par(threads),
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
        let (d, width) = (self.cfg.dim, self.cfg.num_heads * self.cfg.head_dim);
        let rows = kv.layout.context_rows;
        let sc = &mut self.sc;
        self.text_l0
            .forward(kv.context(), rows, &mut sc.ctx_tmp, self.par);
        act::gelu_tanh_inplace(&mut sc.ctx_tmp[..rows * d]);
        self.text_l2
            .forward(&sc.ctx_tmp, rows, &mut sc.ctx, self.par);
        for (b, (k, v)) in self
            .blocks
            .iter()
            .zip(self.cross_k.iter_mut().zip(self.cross_v.iter_mut()))
        {
            b.cross_attn.k.forward(&sc.ctx, rows, k, self.par);
            rms_norm_inplace(
                &mut k[..rows * width],
                width,
                self.cfg.eps,
                &b.cross_attn.norm_k,
            );
            b.cross_attn.v.forward(&sc.ctx, rows, v, self.par);
        }
    }

    fn velocity(&mut self, step: usize, kv: &KvCacheView<'_>) {
        let cfg = &self.cfg;
        let (d, width, hz) = (cfg.dim, cfg.num_heads * cfg.head_dim, cfg.horizon);
        let (s, rows) = (kv.layout.num_tokens, kv.layout.context_rows);
        let sc = &mut self.sc;
        self.action_encoder.forward(&sc.x, hz, &mut sc.a, self.par);
        for (i, b) in self.blocks.iter().enumerate() {
            let e = &self.step_mod[step][i];
            let (sh1, sc1, g1) = (&e[0..d], &e[d..2 * d], &e[2 * d..3 * d]);
            let (sh2, sc2, g2) = (&e[3 * d..4 * d], &e[4 * d..5 * d], &e[5 * d..6 * d]);
            layer_norm_modulated(&sc.a, &mut sc.h, d, cfg.eps, sh1, sc1);
            let sa = &b.self_attn;
            sa.q.forward(&sc.h, hz, &mut sc.q, self.par);
            rms_norm_inplace(&mut sc.q, width, cfg.eps, &sa.norm_q);
            sa.k.forward(&sc.h, hz, &mut sc.k, self.par);
            rms_norm_inplace(&mut sc.k, width, cfg.eps, &sa.norm_k);
            sa.v.forward(&sc.h, hz, &mut sc.v, self.par);
            self.rope_actions.apply(&mut sc.q, cfg.num_heads);
            self.rope_actions.apply(&mut sc.k, cfg.num_heads);
            // Hub layer i's K̂ and V, as they are, where they lie in shared memory.
            let segs = [
                KvSegment {
                    k: &sc.k,
                    v: &sc.v,
                    rows: hz,
                    stride: width,
                },
                KvSegment {
                    k: kv.k(i),
                    v: kv.v(i),
                    rows: s,
                    stride: width,
                },
            ];
            attention(
                &sc.q,
                hz,
                width,
                &segs,
                &mut sc.attn,
                &mut sc.self_scratch,
                self.parallel_heads,
            );
            sa.o.forward(&sc.attn, hz, &mut sc.tmp, self.par);
            add_gated(&mut sc.a, &sc.tmp, g1);
            let ca = &b.cross_attn;
            layer_norm_affine(&sc.a, &mut sc.h, d, cfg.eps, &b.norm3_w, &b.norm3_b);
            ca.q.forward(&sc.h, hz, &mut sc.q, self.par);
            rms_norm_inplace(&mut sc.q, width, cfg.eps, &ca.norm_q);
            let seg = [KvSegment {
                k: &self.cross_k[i],
                v: &self.cross_v[i],
                rows,
                stride: width,
            }];
            attention(
                &sc.q,
                hz,
                width,
                &seg,
                &mut sc.attn,
                &mut sc.cross_scratch,
                self.parallel_heads,
            );
            ca.o.forward(&sc.attn, hz, &mut sc.tmp, self.par);
            for (x, t) in sc.a.iter_mut().zip(&sc.tmp) {
                *x += t;
            }
            layer_norm_modulated(&sc.a, &mut sc.h, d, cfg.eps, sh2, sc2);
            b.ffn.forward(&sc.h, hz, &mut sc.ffn, &mut sc.tmp, self.par);
            add_gated(&mut sc.a, &sc.tmp, g2);
        }
        self.head.forward(&sc.a, hz, &mut sc.vel, self.par);
    }

    /// The whole head on one frame from `noise`: context, then the Euler sampler.
    pub fn run(&mut self, kv: &KvCacheView<'_>, noise: &[f32], actions: &mut [f32]) {
        dit::on_pool(|| self.run_on_pool(kv, noise, actions));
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
        let (hz, d, w, f) = (
            c.horizon as f64,
            c.dim as f64,
            (c.num_heads * c.head_dim) as f64,
            c.ffn_dim as f64,
        );
        let (s, rows) = (self.kv.num_tokens() as usize, self.kv.context_rows as usize);
        let td = self.kv.text_dim as f64;
        let ctx = 2.0 * rows as f64 * (td * d + d * d)
            + c.num_layers as f64 * 2.0 * 2.0 * rows as f64 * d * w;
        let block = 2.0 * hz * d * w * 6.0
            + 2.0 * hz * d * f * 2.0
            + dit::attention::attention_flops(c.horizon, c.horizon + s, c.num_heads, c.head_dim)
            + dit::attention::attention_flops(c.horizon, rows, c.num_heads, c.head_dim);
        ctx + c.steps as f64
            * (2.0 * hz * c.action_dim as f64 * d * 2.0 + c.num_layers as f64 * block)
    }
}

/// Builds a MoT head from its `[heads.NAME]` table.
pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<MotHead, HeadBuildError> {
    let err = |message: String| HeadBuildError::Config {
        name: entry.name.clone(),
        message,
    };
    let mut cfg: MotConfig = toml::Value::Table(entry.table.clone())
        .try_into()
        .map_err(|e: toml::de::Error| err(e.message().to_string()))?;
    cfg.weights = cfg.weights.map(|p| entry.base_dir.join(p));
    let threads = cfg
        .threads
        .unwrap_or_else(|| entry.cores.as_ref().map_or(1, Vec::len));
    let mut w = open_weights(entry, cfg.weights.as_deref(), cfg.seed)?;
    MotHead::load(w.as_mut(), cfg, kv, threads).map_err(err)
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
        self.run(kv, &noise, out);
        self.noise_buf = noise;
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: std::mem::size_of_val(kv.payload()) as u64,
        })
    }
}
