//! The Wan2.2-TI2V-5B DiT over the conditioning frame (docs/design.md §5.1), writing every layer's K
//! (normed and 3D-rotated) and V straight into the caller's KV buffer: in the hub that buffer is
//! the loaned shared-memory sample, so there is no intermediate KV buffer and no copy. An f32
//! cache is written by the blocks themselves; a bf16 cache (`pipeline.kv_dtype = "bf16"`) gets
//! each layer's K and V rounded in as soon as the block has computed them in a one-layer f32
//! scratch, which the block's own attention reads (so the hub computes on f32 keys either way).
//!
//! Weights use the native Wan2.2 names (docs/design.md §6) plus `proprio_encoder`; `head.*` is never run.
//!
//! Upstream: Wan2.2's `WanModel.forward` (`wan/modules/model.py`) up to each block's K and V, as
//! Fast-WAM runs the video expert once per frame (`MoT.prefill_video_cache`,
//! `src/fastwam/models/wan22/mot.py`).

use crate::block::{add_modulation, BlockContext, BlockScratch, ContextKv, DitBlock, Modulation};
use crate::modules::{TextEmbedding, TimeEmbedding};
use crate::Linear;
use checkpoint::{Init, WeightError, WeightSource};
use kernels::attention::{attention, AttentionScratch, KvSegment};
use kernels::rope::{RopeSplitError, RopeTable};
use kernels::Par;
use kv_format::{KvLayout, KvPart, KvValuesMut};

pub use model_config::wan::Config;

/// Building or running the hub failed.
#[derive(Debug, thiserror::Error)]
pub enum HubError {
    #[error(transparent)]
    Weights(#[from] WeightError),
    #[error("hub.model.head_dim: {0}")]
    Rope(#[from] RopeSplitError),
    #[error("{what}: expected {expected} values, found {found}")]
    Input {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("hub.model.num_layers must be at least 1")]
    NoLayers,
    #[error("latent grid {latent:?} is not divisible by the patch {patch:?}")]
    Grid {
        latent: [usize; 3],
        patch: [usize; 3],
    },
}

/// One Wan block: self-attention, cross-attention over the context, FFN, 6-way modulation.
pub type Block = DitBlock;

/// One prompt's cached part of the context: the raw rows, and every block's cross-attention K/V
/// of those rows, with one more row per layer kept free for the frame's proprio token.
pub struct PromptContext {
    pub sha256: [u8; 32],
    /// `[L_t, text_dim]`.
    pub raw: Vec<f32>,
    /// Per block `[L_t + 1, dim]` (the last row is the proprio row, rewritten every frame).
    pub cross_k: Vec<Vec<f32>>,
    pub cross_v: Vec<Vec<f32>>,
}

/// Scratch buffers, sized once from the config and the token grid.
struct Scratch {
    patches: Vec<f32>,
    x: Vec<f32>,
    block: BlockScratch,
    proprio_raw: Vec<f32>,
    ctx_row: Vec<f32>,
    ctx_tmp: Vec<f32>,
    self_scratch: AttentionScratch,
    /// One layer's K then V `[2, S_v, D'_v]` in f32, for a bf16 cache.
    layer_kv: Vec<f32>,
    /// One layer's keys before their norm and RoPE `[S_v, D'_v]` (empty unless the hub
    /// publishes them: [`WanHub::publish_raw_keys`]).
    raw_k: Vec<f32>,
}

/// The hub model for one token grid.
pub struct WanHub {
    pub cfg: Config,
    pub grid: [usize; 3],
    pub tokens: usize,
    pub text_len: usize,
    pub patch_embedding: Linear,
    pub time: TimeEmbedding,
    pub text_embedding: TextEmbedding,
    pub proprio_encoder: Option<Linear>,
    pub blocks: Vec<Block>,
    /// Per block `modulation_ℓ + t_mod`: constant, since every conditioning-frame token has t = 0.
    block_mod: Vec<Vec<f32>>,
    rope: RopeTable,
    scratch: Scratch,
    par: Par,
    parallel_heads: bool,
}

impl WanHub {
    /// Loads the hub for latents of grid `latent_size` (F, H_l, W_l) and `text_len` prompt rows,
    /// computing with `threads` threads.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: &Config,
        latent_size: [usize; 3],
        text_len: usize,
        threads: usize,
    ) -> Result<Self, HubError> {
        let d = cfg.dim;
        let p = cfg.patch;
        if cfg.num_layers == 0 {
            return Err(HubError::NoLayers);
        }
        if latent_size.iter().zip(p).any(|(&s, p)| s % p != 0) {
            return Err(HubError::Grid {
                latent: latent_size,
                patch: p,
            });
        }
        let grid = [
            latent_size[0] / p[0],
            latent_size[1] / p[1],
            latent_size[2] / p[2],
        ];
        let tokens: usize = grid.iter().product();
        let rope = RopeTable::rope_3d(grid, cfg.head_dim, cfg.rope_theta)?;
        let patch_len = cfg.in_dim * p[0] * p[1] * p[2];
        let bound = 1.0 / (patch_len as f32).sqrt();
        let patch_embedding = Linear {
            weight: crate::linear::load_weight(
                w,
                "patch_embedding.weight",
                &[d, cfg.in_dim, p[0], p[1], p[2]],
                (d, patch_len),
                Init::Uniform(bound),
            )?,
            bias: Some(w.tensor("patch_embedding.bias", &[d], Init::Uniform(bound))?),
        };
        let time = TimeEmbedding::load(w, cfg.freq_dim, d)?;
        let text_embedding = TextEmbedding::load(w, cfg.text_dim, d)?;
        let proprio_encoder = if cfg.proprio_dim > 0 {
            Some(Linear::load(
                w,
                "proprio_encoder",
                cfg.proprio_dim,
                cfg.text_dim,
                true,
            )?)
        } else {
            None
        };
        let blocks = (0..cfg.num_layers)
            .map(|i| {
                let shape = (cfg.dim, cfg.dim, cfg.ffn_dim);
                Block::load(w, &format!("blocks.{i}"), shape, true)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let t_mod = time.t_mod(0.0);
        let block_mod = blocks
            .iter()
            .map(|b| add_modulation(&b.modulation, &t_mod))
            .collect();
        let ctx_rows = text_len + usize::from(cfg.proprio_dim > 0);
        let scratch = Scratch {
            patches: vec![0.0; tokens * patch_len],
            x: vec![0.0; tokens * d],
            block: BlockScratch::new(&blocks[0], cfg.num_heads, tokens, ctx_rows),
            proprio_raw: vec![0.0; cfg.text_dim],
            ctx_row: vec![0.0; d],
            ctx_tmp: vec![0.0; d],
            self_scratch: AttentionScratch::new(cfg.num_heads, cfg.head_dim, tokens, tokens),
            layer_kv: vec![0.0; 2 * tokens * d],
            raw_k: Vec::new(),
        };
        Ok(Self {
            cfg: cfg.clone(),
            grid,
            tokens,
            text_len,
            patch_embedding,
            time,
            text_embedding,
            proprio_encoder,
            blocks,
            block_mod,
            rope,
            scratch,
            par: kernels::par(threads),
            parallel_heads: threads > 1,
        })
    }

    /// The KV payload layout this hub writes.
    pub fn layout(&self) -> KvLayout {
        KvLayout {
            num_layers: self.cfg.num_layers,
            num_tokens: self.tokens,
            kv_dim: self.cfg.num_heads * self.cfg.head_dim,
            context_rows: self.context_rows(),
            text_dim: self.cfg.text_dim,
            raw_keys: !self.scratch.raw_k.is_empty(),
        }
    }

    /// From now on every frame's payload also holds every layer's keys before their norm and
    /// RoPE (`W_k h + b_k`, `[L_v, S_v, D'_v]` after the context section: the layout's raw keys,
    /// which a `fuse_then_norm_rope` head mixes).
    pub fn publish_raw_keys(&mut self) {
        self.scratch.raw_k = vec![0.0; self.tokens * self.cfg.num_heads * self.cfg.head_dim];
    }

    /// L_t + 1 with a proprio row, else L_t.
    pub fn context_rows(&self) -> usize {
        self.text_len + usize::from(self.cfg.proprio_dim > 0)
    }

    /// Caches a prompt: `text_embedding` of its rows and each block's cross-attention K/V of them.
    /// `rows` is `[L_t, text_dim]`.
    pub fn prepare_prompt(
        &self,
        sha256: [u8; 32],
        rows: Vec<f32>,
    ) -> Result<PromptContext, HubError> {
        let (lt, d) = (self.text_len, self.cfg.dim);
        if rows.len() != lt * self.cfg.text_dim {
            return Err(HubError::Input {
                what: "prompt embedding [text_len, text_dim]",
                expected: lt * self.cfg.text_dim,
                found: rows.len(),
            });
        }
        let n = self.context_rows();
        let mut ctx = vec![0.0; lt * d];
        let mut tmp = vec![0.0; lt * d];
        self.text_embedding
            .forward(&rows, lt, &mut tmp, &mut ctx, self.par);
        let mut cross_k = Vec::with_capacity(self.blocks.len());
        let mut cross_v = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let mut k = vec![0.0; n * d];
            let mut v = vec![0.0; n * d];
            cross(b).context_kv(&ctx, lt, self.cfg.eps, (&mut k, &mut v), self.par);
            cross_k.push(k);
            cross_v.push(v);
        }
        Ok(PromptContext {
            sha256,
            raw: rows,
            cross_k,
            cross_v,
        })
    }

    /// Runs the frame: `latent [C_in, F, H_l, W_l]`, `proprio [P]`, the prompt's cached context;
    /// writes every layer's K̂ and V, then the raw context section, into `kv` (the layout's
    /// length, f32 or bf16).
    pub fn forward(
        &mut self,
        latent: &[f32],
        proprio: &[f32],
        prompt: &mut PromptContext,
        mut kv: KvValuesMut<'_>,
    ) -> Result<(), HubError> {
        let cfg = &self.cfg;
        let (d, s) = (cfg.dim, self.tokens);
        let layout = self.layout();
        let [p0, p1, p2] = cfg.patch;
        let [lf, lh, lw] = [self.grid[0] * p0, self.grid[1] * p1, self.grid[2] * p2];
        for (what, expected, found) in [
            (
                "latent [C_in, F, H_l, W_l]",
                cfg.in_dim * lf * lh * lw,
                latent.len(),
            ),
            ("proprio [P]", cfg.proprio_dim, proprio.len()),
            ("KV buffer", layout.total_len(), kv.len()),
        ] {
            if expected != found {
                return Err(HubError::Input {
                    what,
                    expected,
                    found,
                });
            }
        }
        let ctx_rows = self.context_rows();
        let sc = &mut self.scratch;
        // 1. Patch embedding: Conv3d with kernel = stride = patch is a matmul over patches,
        //    each patch flattened as (c, kt, kh, kw) like the weight [dim, C_in, pt, ph, pw].
        let patch_len = self.patch_embedding.in_dim();
        let [gf, gh, gw] = self.grid;
        for f in 0..gf {
            for y in 0..gh {
                for x in 0..gw {
                    let tok = (f * gh + y) * gw + x;
                    let dst = &mut sc.patches[tok * patch_len..(tok + 1) * patch_len];
                    let mut i = 0;
                    for c in 0..cfg.in_dim {
                        for kt in 0..p0 {
                            for ky in 0..p1 {
                                let row = ((c * lf + f * p0 + kt) * lh + y * p1 + ky) * lw + x * p2;
                                dst[i..i + p2].copy_from_slice(&latent[row..row + p2]);
                                i += p2;
                            }
                        }
                    }
                }
            }
        }
        self.patch_embedding
            .forward(&sc.patches, s, &mut sc.x, self.par);

        // 3. Context: the proprio row, through text_embedding, and each block's cross K/V of it.
        let lt = self.text_len;
        if let Some(enc) = &self.proprio_encoder {
            enc.forward(proprio, 1, &mut sc.proprio_raw, Par::Seq);
            self.text_embedding.forward(
                &sc.proprio_raw,
                1,
                &mut sc.ctx_tmp,
                &mut sc.ctx_row,
                Par::Seq,
            );
            // The last block runs no cross-attention: its row is not needed.
            let with_cross = self.blocks.len().saturating_sub(1);
            let rows = prompt.cross_k.iter_mut().zip(prompt.cross_v.iter_mut());
            for (b, (k, v)) in self.blocks.iter().zip(rows).take(with_cross) {
                let row = (&mut k[lt * d..(lt + 1) * d], &mut v[lt * d..(lt + 1) * d]);
                cross(b).context_kv(&sc.ctx_row, 1, cfg.eps, row, Par::Seq);
            }
        }

        // 4. The blocks; each writes its K̂ and V in place into the KV buffer.
        let step = BlockStep {
            cfg,
            rope: &self.rope,
            par: self.par,
            parallel_heads: self.parallel_heads,
            tokens: s,
            ctx_rows,
        };
        let last = self.blocks.len().saturating_sub(1);
        for (l, b) in self.blocks.iter().enumerate() {
            // The last block is needed only up to its K and V.
            let cross = (l != last).then(|| (&prompt.cross_k[l][..], &prompt.cross_v[l][..]));
            step.run_into(b, &self.block_mod[l], sc, &layout, l, &mut kv, cross);
        }

        // The raw context section: the prompt rows, then the proprio token row.
        let (ctx, td) = (layout.context_offset(), cfg.text_dim);
        kv.store(ctx, &prompt.raw);
        if self.proprio_encoder.is_some() {
            kv.store(ctx + lt * td, &sc.proprio_raw);
        }
        Ok(())
    }

    /// FLOPs of one frame (prompt K/V cached): the matmuls of the patch embedding, the proprio
    /// context row, every block, and attention.
    pub fn flops(&self) -> f64 {
        let (s, d) = (self.tokens as f64, self.cfg.dim as f64);
        let l = self.cfg.num_layers as f64;
        let full = self.block_flops();
        let last = 2.0 * s * d * d * 2.0; // k, v
        let proprio = if self.proprio_encoder.is_some() {
            2.0 * (self.cfg.proprio_dim as f64 * self.cfg.text_dim as f64
                + self.cfg.text_dim as f64 * d
                + d * d)
                + (l - 1.0).max(0.0) * 2.0 * 2.0 * d * d
        } else {
            0.0
        };
        self.patch_embedding.flops(self.tokens) + (l - 1.0).max(0.0) * full + last + proprio
    }
}

/// The cross-attention of a hub block (every hub block loads one).
fn cross(b: &Block) -> &crate::block::CrossAttention {
    b.cross
        .as_ref()
        .expect("hub blocks are loaded with their cross-attention")
}

/// What every block step shares.
struct BlockStep<'a> {
    cfg: &'a Config,
    rope: &'a RopeTable,
    par: Par,
    parallel_heads: bool,
    tokens: usize,
    ctx_rows: usize,
}

impl BlockStep<'_> {
    /// [`BlockStep::run`] for layer `l`, its K and V written into `kv`: in place for an f32
    /// cache, through the one-layer scratch and rounded for a bf16 one.
    #[allow(clippy::too_many_arguments)]
    fn run_into(
        &self,
        b: &Block,
        e: &[f32],
        sc: &mut Scratch,
        layout: &KvLayout,
        l: usize,
        kv: &mut KvValuesMut<'_>,
        cross: Option<(&[f32], &[f32])>,
    ) {
        let (start, section) = (layout.offset(l, KvPart::K, 0, 0), layout.section_len());
        debug_assert_eq!(layout.offset(l, KvPart::V, 0, 0), start + section);
        let mut raw = std::mem::take(&mut sc.raw_k);
        let raw_k = layout.raw_keys.then_some(&mut raw[..]);
        match kv {
            KvValuesMut::F32(kv) => {
                let (k, v) = kv[start..start + 2 * section].split_at_mut(section);
                self.run(b, e, sc, k, v, raw_k, cross);
            }
            KvValuesMut::Bf16(kv) => {
                let mut layer = std::mem::take(&mut sc.layer_kv);
                let (k, v) = layer.split_at_mut(section);
                self.run(b, e, sc, k, v, raw_k, cross);
                kernels::bf16::store_bf16_par(
                    &layer,
                    &mut kv[start..start + 2 * section],
                    self.par,
                );
                sc.layer_kv = layer;
            }
        }
        if layout.raw_keys {
            kv.store(layout.raw_k(l).start, &raw);
        }
        sc.raw_k = raw;
    }

    /// One block on `sc.x`: writes K̂ into `k` and V into `v`; with the block's cross-attention
    /// K/V (`cross`), runs the rest of the block too (self-attention, cross-attention, FFN).
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        b: &Block,
        e: &[f32],
        sc: &mut Scratch,
        k: &mut [f32],
        v: &mut [f32],
        raw_k: Option<&mut [f32]>,
        cross: Option<(&[f32], &[f32])>,
    ) {
        let (cfg, s) = (self.cfg, self.tokens);
        let d = cfg.dim;
        let m = Modulation::split(e, d);
        let cx = BlockContext {
            eps: cfg.eps,
            heads: cfg.num_heads,
            rope: self.rope,
            par: self.par,
        };
        // The last block is needed only up to its K and V: no queries, nothing after them.
        let with_q = cross.is_some();
        b.pre_attention(&sc.x, s, &m, &cx, &mut sc.block, (k, v), with_q, raw_k);
        let Some((cross_k, cross_v)) = cross else {
            return;
        };
        let seg = [KvSegment {
            k,
            v,
            rows: s,
            stride: d,
        }];
        let blk = &mut sc.block;
        attention(
            &blk.q,
            s,
            d,
            &seg,
            &mut blk.attn,
            &mut sc.self_scratch,
            self.parallel_heads,
        );
        let context = ContextKv {
            k: cross_k,
            v: cross_v,
            rows: self.ctx_rows,
        };
        b.post_attention(&mut sc.x, s, &m, &cx, blk, Some(context));
    }
}

impl WanHub {
    /// Runs block `l` in full (self-attention, cross-attention with the prompt's cached K/V, FFN)
    /// on the current hidden state, writing its K and V into `kv`: the unit the benchmark times.
    pub fn run_full_block(&mut self, l: usize, prompt: &PromptContext, mut kv: KvValuesMut<'_>) {
        let layout = self.layout();
        let step = BlockStep {
            cfg: &self.cfg,
            rope: &self.rope,
            par: self.par,
            parallel_heads: self.parallel_heads,
            tokens: self.tokens,
            ctx_rows: self.context_rows(),
        };
        step.run_into(
            &self.blocks[l],
            &self.block_mod[l],
            &mut self.scratch,
            &layout,
            l,
            &mut kv,
            Some((&prompt.cross_k[l], &prompt.cross_v[l])),
        );
    }

    /// FLOPs of one full block.
    pub fn block_flops(&self) -> f64 {
        self.blocks[0].flops(
            self.tokens,
            self.tokens,
            self.context_rows(),
            self.cfg.num_heads,
        )
    }
}
