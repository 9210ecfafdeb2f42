//! One Wan2.2 DiT block, the forward that the hub (docs/design.md §5.1), the MoT baseline (§5.4) and the
//! action head (§5.3) all run. It follows Wan2.2's `WanAttentionBlock.forward`
//! (`wan/modules/model.py`) and Fast-WAM's action expert, which reuses that block on the action
//! tokens (`src/fastwam/models/wan22/mot.py`, `MoT`, the `mixtures.action` expert).
//!
//! As in candle's `mmdit/blocks.rs`, the block is split around its self-attention:
//! [`DitBlock::pre_attention`] (modulated LayerNorm, then q, k, v with their norms and RoPE) and
//! [`DitBlock::post_attention`] (output projection and gate, the cross-attention where the block
//! has one, the FFN). The self-attention between them is the caller's, since that is where the
//! three differ: the hub attends over its own keys (which it writes straight into the shared
//! KV sample), MoT over `[k_action; K̂_i]` read in place, the action head over `[k; K̃_j]` packed
//! once per frame.
//!
//! Every element-wise pass runs on both halves of the rows at once when the block computes in
//! parallel ([`crate::split_rows`]): a serial stretch between two parallel products costs more
//! than the stretch itself.

use crate::linear::forward_shared;
use crate::modules::{add_gated, AttnProjections, FeedForward};
use crate::Linear;
use checkpoint::{Init, WeightError, WeightSource};
use kernels::attention::{attention, AttentionScratch, KvSegment};
use kernels::norm::{layer_norm_affine, layer_norm_modulated, rms_norm_inplace};
use kernels::rope::RopeTable;
use kernels::{split_rows, split_rows_pair, Par};

/// One half of the 6-way modulation: `LN(x)·(1 + scale) + shift` before a sub-layer, its output
/// times `gate` into the residual.
#[derive(Debug, Clone, Copy)]
pub struct ModulationOut<'a> {
    pub shift: &'a [f32],
    pub scale: &'a [f32],
    pub gate: &'a [f32],
}

/// `(sh1, sc1, g1, sh2, sc2, g2) = modulation + t_mod` (docs/design.md §5.1 step 4), split once.
#[derive(Debug, Clone, Copy)]
pub struct Modulation<'a> {
    /// Around the self-attention.
    pub attn: ModulationOut<'a>,
    /// Around the FFN.
    pub ffn: ModulationOut<'a>,
}

impl<'a> Modulation<'a> {
    /// Splits `e [6·dim]` in Wan2.2's order: shift, scale, gate of the attention, then of the FFN.
    pub fn split(e: &'a [f32], dim: usize) -> Self {
        assert_eq!(e.len(), 6 * dim, "a modulation holds 6 rows of {dim}");
        let row = |i: usize| &e[i * dim..(i + 1) * dim];
        Self {
            attn: ModulationOut {
                shift: row(0),
                scale: row(1),
                gate: row(2),
            },
            ffn: ModulationOut {
                shift: row(3),
                scale: row(4),
                gate: row(5),
            },
        }
    }
}

/// `modulation_ℓ + t_mod`, `[6·dim]`.
pub fn add_modulation(modulation: &[f32], t_mod: &[f32]) -> Vec<f32> {
    modulation.iter().zip(t_mod).map(|(m, t)| m + t).collect()
}

/// The cross-attention of a block over a context: `norm3` (LayerNorm with affine), then attention
/// with q, k RMS-normed, no RoPE and no gate.
pub struct CrossAttention {
    pub attn: AttnProjections,
    pub norm3_w: Vec<f32>,
    pub norm3_b: Vec<f32>,
}

impl CrossAttention {
    /// The context's keys (RMS-normed) and values: `k, v [rows, width]` from `ctx [rows, dim]`
    /// (`text_embedding` of the context rows). The hub caches them per prompt, MoT per frame.
    pub fn context_kv(
        &self,
        ctx: &[f32],
        rows: usize,
        eps: f64,
        (k, v): (&mut [f32], &mut [f32]),
        par: Par,
    ) {
        let width = self.attn.k.out_dim();
        self.attn.k.forward(ctx, rows, k, par);
        rms_norm_inplace(&mut k[..rows * width], width, eps, &self.attn.norm_k);
        self.attn.v.forward(ctx, rows, v, par);
    }
}

/// The keys and values a block's cross-attention reads, `[rows, width]`.
#[derive(Debug, Clone, Copy)]
pub struct ContextKv<'a> {
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub rows: usize,
}

/// The weights of one block under the Wan2.2 / Fast-WAM names (`blocks.N.*`): `self_attn.*`,
/// `cross_attn.*` and `norm3.*` where the block has a cross-attention, `ffn.{0,2}.*`,
/// `modulation [1, 6, dim]`. `dim` is the residual width, `width` the attention's (heads ×
/// head_dim): equal in the hub, the hub's attention width in MoT, the head's own in the action
/// head.
pub struct DitBlock {
    pub self_attn: AttnProjections,
    pub cross: Option<CrossAttention>,
    pub ffn: FeedForward,
    /// `modulation [1, 6, dim]`.
    pub modulation: Vec<f32>,
}

/// What a block forward needs besides its weights and its rows.
#[derive(Clone, Copy)]
pub struct BlockContext<'a> {
    pub eps: f64,
    /// Attention heads (RoPE rotates each head's channels with the same table).
    pub heads: usize,
    /// The rotation of q and k: the hub's 3D table, or a head's 1D table over its actions.
    pub rope: &'a RopeTable,
    pub par: Par,
}

impl BlockContext<'_> {
    fn parallel(&self) -> bool {
        kernels::is_parallel(self.par)
    }
}

/// What a block forward writes besides the residual, sized once for `rows` rows. The caller
/// writes the self-attention output into [`BlockScratch::attn`] between the two halves.
pub struct BlockScratch {
    /// The normed input of the current sub-layer, `[rows, dim]`.
    pub h: Vec<f32>,
    /// The queries, `[rows, width]` (the self-attention's, then the cross-attention's).
    pub q: Vec<f32>,
    /// The self-attention output, `[rows, width]`.
    pub attn: Vec<f32>,
    tmp: Vec<f32>,
    ffn: Vec<f32>,
    cross: AttentionScratch,
}

impl BlockScratch {
    /// Scratch for `rows` rows of `block`, over at most `context_rows` rows of context.
    pub fn new(block: &DitBlock, heads: usize, rows: usize, context_rows: usize) -> Self {
        let (dim, width) = (block.dim(), block.width());
        Self {
            h: vec![0.0; rows * dim],
            q: vec![0.0; rows * width],
            attn: vec![0.0; rows * width],
            tmp: vec![0.0; rows * dim],
            ffn: vec![0.0; rows * block.ffn.up.out_dim()],
            cross: AttentionScratch::new(heads, width / heads.max(1), rows, context_rows.max(1)),
        }
    }
}

impl DitBlock {
    /// Loads `<prefix>.*`; `cross`: whether the block has a cross-attention.
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        (dim, width, ffn_dim): (usize, usize, usize),
        cross: bool,
    ) -> Result<Self, WeightError> {
        let self_attn = AttnProjections::load(w, &format!("{prefix}.self_attn"), dim, width)?;
        let cross = if cross {
            Some(CrossAttention {
                attn: AttnProjections::load(w, &format!("{prefix}.cross_attn"), dim, width)?,
                norm3_w: crate::modules::norm_weight(w, &format!("{prefix}.norm3.weight"), dim)?,
                norm3_b: w.tensor(&format!("{prefix}.norm3.bias"), &[dim], Init::Const(0.0))?,
            })
        } else {
            None
        };
        Ok(Self {
            self_attn,
            cross,
            ffn: FeedForward::load(w, &format!("{prefix}.ffn"), dim, ffn_dim)?,
            modulation: w.tensor(
                &format!("{prefix}.modulation"),
                &[1, 6, dim],
                Init::Normal(1.0 / (dim as f32).sqrt()),
            )?,
        })
    }

    /// The residual width.
    pub fn dim(&self) -> usize {
        self.self_attn.q.in_dim()
    }

    /// The attention width (heads × head_dim).
    pub fn width(&self) -> usize {
        self.self_attn.q.out_dim()
    }

    /// The block's self-attention and FFN products in the order a forward runs them: q, k, v, o,
    /// FFN up, FFN down.
    pub fn linears(&self) -> [&Linear; 6] {
        let a = &self.self_attn;
        [&a.q, &a.k, &a.v, &a.o, &self.ffn.up, &self.ffn.down]
    }

    /// `h = LN(x)·(1 + sc1) + sh1` into `sc.h`; `k = RoPE(RMSNorm_k(W_k h + b))` into `k`,
    /// `v = W_v h + b` into `v` (both `[rows, width]`, anywhere: the hub passes its layer's
    /// slices of the KV sample); with `with_q`, `q = RoPE(RMSNorm_q(W_q h + b))` into `sc.q`.
    /// With `raw_k` (`[rows, width]`), also the keys before their norm and RoPE, `W_k h + b`
    /// (the hub's raw keys section).
    #[allow(clippy::too_many_arguments)]
    pub fn pre_attention(
        &self,
        x: &[f32],
        rows: usize,
        m: &Modulation<'_>,
        cx: &BlockContext<'_>,
        sc: &mut BlockScratch,
        (k, v): (&mut [f32], &mut [f32]),
        with_q: bool,
        raw_k: Option<&mut [f32]>,
    ) {
        let (dim, width) = (self.dim(), self.width());
        let (k, v) = (&mut k[..rows * width], &mut v[..rows * width]);
        let h = &mut sc.h[..rows * dim];
        split_rows(h, dim, cx.parallel(), |r0, h| {
            let x = &x[r0 * dim..r0 * dim + h.len()];
            layer_norm_modulated(x, h, dim, cx.eps, m.attn.shift, m.attn.scale);
        });
        let sa = &self.self_attn;
        let q = &mut sc.q[..rows * width];
        // One input, three products: in bf16 h is packed once for all of them.
        if with_q {
            forward_shared(
                h,
                rows,
                [(&sa.q, q), (&sa.k, &mut *k), (&sa.v, &mut *v)],
                cx.par,
            );
        } else {
            forward_shared(h, rows, [(&sa.k, &mut *k), (&sa.v, &mut *v)], cx.par);
        }
        if let Some(raw) = raw_k {
            raw[..rows * width].copy_from_slice(k);
        }
        let q = &mut sc.q[..rows * width];
        let qk_norm = |x: &mut [f32], w: &[f32]| {
            rms_norm_inplace(x, width, cx.eps, w);
            cx.rope.apply(x, cx.heads);
        };
        match (with_q, cx.parallel()) {
            (true, true) => {
                rayon::join(|| qk_norm(q, &sa.norm_q), || qk_norm(k, &sa.norm_k));
            }
            (true, false) => {
                qk_norm(q, &sa.norm_q);
                qk_norm(k, &sa.norm_k);
            }
            (false, _) => qk_norm(k, &sa.norm_k),
        }
    }

    /// The rest of the block on `x [rows, dim]`, given the self-attention output in `sc.attn`:
    /// `x += g1·(W_o·attn + b_o)`; with `context` (the block must have a cross-attention),
    /// `x += CrossAttn(LN3(x), context)`; then `x += g2·FFN(LN(x)·(1 + sc2) + sh2)`.
    pub fn post_attention(
        &self,
        x: &mut [f32],
        rows: usize,
        m: &Modulation<'_>,
        cx: &BlockContext<'_>,
        sc: &mut BlockScratch,
        context: Option<ContextKv<'_>>,
    ) {
        let (dim, width) = (self.dim(), self.width());
        let parallel = cx.parallel();
        let x = &mut x[..rows * dim];
        let (h, tmp) = (&mut sc.h[..rows * dim], &mut sc.tmp[..rows * dim]);
        self.self_attn.o.forward(&sc.attn, rows, tmp, cx.par);
        match context {
            None => {
                // The gate and the next norm in one pass over the rows.
                let tmp = &*tmp;
                split_rows_pair((x, dim), (h, dim), parallel, |r0, x, h| {
                    add_gated(x, &tmp[r0 * dim..r0 * dim + x.len()], m.attn.gate);
                    layer_norm_modulated(x, h, dim, cx.eps, m.ffn.shift, m.ffn.scale);
                });
            }
            Some(ctx) => {
                let ca = self
                    .cross
                    .as_ref()
                    .expect("post_attention: a context for a block without cross-attention");
                let tmp_r = &*tmp;
                split_rows_pair((x, dim), (h, dim), parallel, |r0, x, h| {
                    add_gated(x, &tmp_r[r0 * dim..r0 * dim + x.len()], m.attn.gate);
                    layer_norm_affine(x, h, dim, cx.eps, &ca.norm3_w, &ca.norm3_b);
                });
                let q = &mut sc.q[..rows * width];
                ca.attn.q.forward(h, rows, q, cx.par);
                split_rows(q, width, parallel, |_, q| {
                    rms_norm_inplace(q, width, cx.eps, &ca.attn.norm_q)
                });
                let seg = [KvSegment {
                    k: ctx.k,
                    v: ctx.v,
                    rows: ctx.rows,
                    stride: width,
                }];
                let out = &mut sc.attn[..rows * width];
                attention(q, rows, width, &seg, out, &mut sc.cross, parallel);
                ca.attn.o.forward(out, rows, tmp, cx.par);
                let tmp = &*tmp;
                split_rows_pair((x, dim), (h, dim), parallel, |r0, x, h| {
                    let t = &tmp[r0 * dim..r0 * dim + x.len()];
                    x.iter_mut().zip(t).for_each(|(x, t)| *x += t);
                    layer_norm_modulated(x, h, dim, cx.eps, m.ffn.shift, m.ffn.scale);
                });
            }
        }
        let ffn = &mut sc.ffn[..rows * self.ffn.up.out_dim()];
        self.ffn.forward(h, rows, ffn, tmp, cx.par);
        let tmp = &*tmp;
        split_rows(x, dim, parallel, |r0, x| {
            add_gated(x, &tmp[r0 * dim..r0 * dim + x.len()], m.ffn.gate)
        });
    }

    /// FLOPs of one forward on `rows` rows with `keys` self-attention keys and `context_rows`
    /// rows of cross-attention context (0: none), `heads` heads.
    pub fn flops(&self, rows: usize, keys: usize, context_rows: usize, heads: usize) -> f64 {
        let (s, d, w) = (rows as f64, self.dim() as f64, self.width() as f64);
        let f = self.ffn.up.out_dim() as f64;
        let hd = self.width() / heads.max(1);
        let attn = kernels::attention::attention_flops(rows, keys, heads, hd);
        let cross = if context_rows > 0 {
            2.0 * s * d * w * 2.0
                + kernels::attention::attention_flops(rows, context_rows, heads, hd)
        } else {
            0.0
        };
        2.0 * s * d * w * 4.0 + 2.0 * s * d * f * 2.0 + attn + cross
    }
}
