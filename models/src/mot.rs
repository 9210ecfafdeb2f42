//! Fast-WAM's MoT action expert (docs/design.md §5.4), the baseline the DoT action expert is
//! measured against. L_a = L_v blocks with the hub's heads and head_dim; block i is a Wan block on
//! the action tokens with its own cross-attention over `text_embedding(C)` of the raw context
//! section, and its self-attention is mixed-context over `[k_action; K̂_i]`, `[v_action; V_i]`:
//! hub layer i's cached keys used as they are (still 3D-rotated), read in place at every
//! denoising step. The same sampler, action_encoder, time embedding and plain head as the
//! action expert; weights under Fast-WAM's ActionDiT names.
//!
//! Upstream: Fast-WAM's `MoT.forward_action_with_video_cache` (`src/fastwam/models/wan22/mot.py`)
//! over the `ActionDiT` expert (`src/fastwam/models/wan22/action_dit.py`).

use crate::block::{BlockContext, BlockScratch, DitBlock, Modulation};
use crate::expert::{ExpertConfig, ExpertLoadError};
use crate::flow::{euler_step, sigmas, step_modulations};
use crate::modules::TimeEmbedding;
use crate::text_context::TextContext;
use crate::Linear;
use checkpoint::WeightSource;
use kernels::attention::{attention, AttentionScratch, KvSegment};
use kernels::rope::RopeTable;
use kernels::Par;
use kv_format::{KvCache, KvShape};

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

/// Fast-WAM's MoT action expert.
pub struct MotExpert {
    pub cfg: ExpertConfig,
    pub action_encoder: Linear,
    pub time: TimeEmbedding,
    /// `text_embedding` and, per frame, every block's cross-attention K (normed) and V.
    pub text: TextContext,
    pub blocks: Vec<MotBlock>,
    pub head: Linear,
    step_mod: Vec<Vec<Vec<f32>>>,
    sigmas: Vec<f64>,
    rope_actions: RopeTable,
    kv: KvShape,
    sc: Scratch,
    par: Par,
    parallel_heads: bool,
}

impl MotExpert {
    /// Builds the expert from its sizes, its weights and the hub's KV shape: it uses the hub's
    /// layers, heads and head_dim as they are.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: ExpertConfig,
        kv: KvShape,
        threads: usize,
    ) -> Result<Self, ExpertLoadError> {
        let (d, width) = (cfg.dim, cfg.width());
        Self::check(&cfg, &kv).map_err(ExpertLoadError::Mismatch)?;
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
            kv,
            sc,
            par: kernels::par(threads),
            parallel_heads: threads > 1,
            cfg,
        })
    }

    /// `text_embedding(C)` of the raw context section, then every block's cross K (normed) and V.
    fn prepare_context(&mut self, kv: &KvCache<'_>) {
        self.text.prepare(kv, &self.blocks, self.cfg.eps, self.par);
    }

    fn velocity(&mut self, step: usize, kv: &KvCache<'_>) {
        let cfg = &self.cfg;
        let (d, width, hz) = (cfg.dim, cfg.width(), cfg.horizon);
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
    pub fn run(&mut self, kv: &KvCache<'_>, noise: &[f32], actions: &mut [f32]) {
        kernels::on_pool(|| self.run_on_pool(kv, noise, actions));
    }

    fn run_on_pool(&mut self, kv: &KvCache<'_>, noise: &[f32], actions: &mut [f32]) {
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

impl MotExpert {
    /// Every size at least 1, and the hub's layers, heads and head_dim as they are: an error
    /// names the key, or both shapes.
    pub fn check(cfg: &ExpertConfig, kv: &KvShape) -> Result<(), String> {
        cfg.check()?;
        if (cfg.num_layers, cfg.num_heads, cfg.head_dim)
            != (
                kv.num_layers as usize,
                kv.num_heads as usize,
                kv.head_dim as usize,
            )
        {
            return Err(format!(
                "a MoT head uses the hub's layers, heads and head_dim as they are: it has {} x {} x {}, the hub {} x {} x {}",
                cfg.num_layers, cfg.num_heads, cfg.head_dim, kv.num_layers, kv.num_heads, kv.head_dim
            ));
        }
        Ok(())
    }

    /// The hub's KV shape the expert was built for.
    pub fn hub(&self) -> &KvShape {
        &self.kv
    }
}
