//! The docking interface (docs/design.md §5.2): KV-Fusion and video–action RoPE realignment, for any
//! head that wants the hub's cache in its own feature space.
//!
//! Literal definition, per head layer j = 0..L_a−1 (the reference every fast path is tested
//! against): undo the 3D RoPE of every layer's K̂; channel-mix with `dock.w_k`, `dock.w_v`
//! `[D'_a, D'_v]`; mix layers per action head h with `A = dock.layer_mix [H_a, L_a, L_v]`;
//! RMSNorm the keys with `dock.norm_k.weight[j]`; re-rotate with the head's 1D RoPE at the
//! token's frame index.
//!
//! Fast path: steps 1–3 are linear and step 1 is the same rotation in every layer, so
//! `K̃_j[:, h] = RoPE3D⁻¹(Σ_ℓ A[h,j,ℓ]·K̂_ℓ)·W_k[h rows]ᵀ`: mix layers first (per token, over the
//! cache as it lies in shared memory, K on one thread and V on the other, on [`kernels::mix`]'s kernel:
//! the RoPE undone in registers, the rows streamed to memory), then project per head with the
//! packed kernel reading the mixed rows in place (the threads split the heads), gather each fused
//! row from the heads' blocks and norm and re-rotate it while in cache. At bf16 precision the
//! mix's coefficients are bf16 (over a bf16 cache the mix multiplies the bf16 values as they
//! are, `VDPBF16PS`) and the mixed matrices are bf16: the projections round their input to bf16
//! as they pack it, so the mix rounds it instead and the matrices take half the bytes (29 MB
//! written and read at the paper shape instead of 58), and the AVX512-BF16 product broadcasts
//! their pairs from where they lie, with nothing packed ([`matmul_bf16_bits`]; a copy into
//! tiles costs 7.5 % of `perf record`'s samples of `head_profile fuse`, the product kernel
//! 40 %). The mixed matrices are stored token-major, each token's `[H_a·L_a, D'_v]` block
//! contiguous and 64-byte aligned, and the blocks 64 bytes further apart than their size, so
//! that a head's rows, one per token, never lie a multiple of 4 KiB apart (rows that do all fall
//! in one L1 set) and the projection reads them with no re-lay.
//!
//! Measured side by side at the paper shape (`wamctl bench head`, alternating builds, 2026-12): the
//! mix on its own kernel took 12-17 ms where faer's GEMM and the undo pass took 17-25 ms
//! (memory-bound: 72 MB read, 58 MB written); the whole docking with the mix streamed
//! 0.75-0.81x as long as with it stored; the projections with the heads split over the threads
//! 0.84-1.03x (median 0.95) as long as with the tokens split; the docking as a whole 0.81-0.91x
//! as long as with faer's mix and the tokens split.

use super::docked::{docked_shape_of, read_docked, write_docked};
use crate::linear::{load_mix, load_weight_blocks};
use checkpoint::{Init, WeightError, WeightSource};
use kernels::faer::linalg::matmul::matmul;
use kernels::faer::{Accum, MatMut, MatRef};
use kernels::mix::{mix_rows, MixWeights, PairRotation};
use kernels::norm::rms_norm_inplace;
use kernels::product::{InputRows, Weight};
use kernels::rope::{RopeSplitError, RopeTable};
use kernels::Par;
use kv_format::{KvCache, KvShape};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How the hub's layers are fused (the paper's ablation ladder).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Fusion {
    /// `dock.layer_mix` over all hub layers.
    #[default]
    KvFusion,
    /// A one-hot on the last hub layer (everything else unchanged).
    FinalLayer,
}

/// The head side of the interface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DockConfig {
    /// H_a.
    pub num_heads: usize,
    /// D_a.
    pub head_dim: usize,
    /// L_a.
    pub num_layers: usize,
    pub fusion: Fusion,
    pub rope_align: bool,
    pub eps: f64,
    /// θ of the head's 1D RoPE.
    pub rope_theta: f64,
}

impl DockConfig {
    /// D'_a = H_a · D_a.
    pub fn width(&self) -> usize {
        self.num_heads * self.head_dim
    }
}

/// Building the dock failed.
#[derive(Debug, thiserror::Error)]
pub enum DockBuildError {
    /// A weight is missing or of the wrong shape (`dock.*`, `lite_kv_fusion_logits [H, L_v, L_a]`).
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The hub's RoPE layout cannot be undone.
    #[error("the hub's RoPE layout: {0}")]
    Rope(#[from] RopeSplitError),
    /// A Lite KV-Fusion logit is not finite.
    #[error("lite_kv_fusion_logits[{head}, {layer}, {action_layer}] = {value}: not finite")]
    Logit {
        head: usize,
        layer: usize,
        action_layer: usize,
        value: f32,
    },
}

/// KV-Fusion weights, RoPE tables and the scratch of the fast path.
pub struct Dock {
    pub cfg: DockConfig,
    pub hub: KvShape,
    /// `dock.w_k [D'_a, D'_v]`, packed once per action head (rows `h·D_a..(h+1)·D_a`).
    pub w_k: Vec<Weight>,
    pub w_v: Vec<Weight>,
    /// `[H_a, L_a, L_v]` (one-hot on the last layer for `final_layer`), as `[H_a·L_a, L_v]`
    /// rows; bf16 at bf16 precision (a weight of the mix's product, docs/design.md §11).
    pub layer_mix: MixWeights,
    /// `[L_a, D'_a]`.
    pub norm_k: Vec<f32>,
    rope3d: RopeTable,
    rope1d: RopeTable,
    /// `[S_v, H_a·L_a, D'_v]`, tokens `token_stride` apart: `Σ_ℓ A[h,j,ℓ]·K̂_ℓ` (then RoPE
    /// undone) and the same of V̂. In the projections' input dtype: bf16 at bf16 precision,
    /// where the projections round their input to bf16 anyway: the mix rounds it instead, with
    /// the same projections' result.
    mixed_k: InputRows,
    mixed_v: InputRows,
    token_stride: usize,
    /// Per token `[S_v, D'_v]`: the 3D RoPE's undo as two factors per value
    /// ([`RopeTable::undo_factors`]), applied by the mix kernel (empty without `rope_align`).
    undo_factors: (Vec<f32>, Vec<f32>),
    /// Write the mixed matrices with streaming stores (they are read back from memory by the
    /// projections, 58 MB later at the paper shape); off only to measure the difference
    /// (`head_profile fuse_stream`).
    pub stream_mix: bool,
    /// `[H_a·L_a, S_v, D_a]`: each head's projection, before it is gathered into the fused rows.
    projected_k: Vec<f32>,
    projected_v: Vec<f32>,
    par: Par,
    parallel: bool,
}

impl Dock {
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: DockConfig,
        hub: KvShape,
        threads: usize,
    ) -> Result<Self, DockBuildError> {
        let (da, dv) = (cfg.width(), hub.kv_dim() as usize);
        let (ha, la, lv) = (cfg.num_heads, cfg.num_layers, hub.num_layers as usize);
        let bound = 1.0 / (dv as f32).sqrt();
        let d = cfg.head_dim;
        // Each head's rows of the projection, packed at the source's precision.
        let mut per_head =
            |name: &str| load_weight_blocks(w, name, (da, dv), d, Init::Uniform(bound));
        let w_k = per_head("dock.w_k")?;
        let w_v = per_head("dock.w_v")?;
        let precision = w.precision();
        let rows = ha * la;
        let init = Init::Const(1.0 / lv as f32);
        let layer_mix = match cfg.fusion {
            Fusion::KvFusion => load_mix(w, "dock.layer_mix", &[ha, la, lv], (rows, lv), init)?,
            Fusion::FinalLayer => {
                // A one-hot on the last hub layer: exact in either dtype.
                let a: Vec<f32> = (0..rows * lv)
                    .map(|i| if i % lv == lv - 1 { 1.0 } else { 0.0 })
                    .collect();
                MixWeights::pack(a, rows, lv, precision)
            }
        };
        let norm_k = w.tensor("dock.norm_k.weight", &[la, da], Init::Const(1.0))?;
        let grid = hub.grid.map(|g| g as usize);
        let s = hub.num_tokens() as usize;
        let rope3d = RopeTable::rope_3d(grid, hub.head_dim as usize, hub.rope_theta)?;
        // b_j: the token's frame index t (0 for every token of the conditioning frame).
        let frame_of: Vec<f64> = (0..s)
            .map(|tok| (tok / (grid[1] * grid[2])) as f64)
            .collect();
        let rope1d = RopeTable::rope_1d(&frame_of, cfg.head_dim, cfg.rope_theta);
        // 64 bytes past the block: each token's block stays 64-byte aligned in either dtype.
        let token_stride = ha * la * dv + 64 / InputRows::bytes_per_value(precision);
        let undo_factors = if cfg.rope_align {
            rope3d.undo_factor_rows(dv)
        } else {
            (Vec::new(), Vec::new())
        };
        Ok(Self {
            cfg,
            hub,
            w_k,
            w_v,
            layer_mix,
            norm_k,
            rope3d,
            rope1d,
            mixed_k: InputRows::zeros(precision, s * token_stride),
            mixed_v: InputRows::zeros(precision, s * token_stride),
            undo_factors,
            stream_mix: true,
            projected_k: vec![0.0; la * s * da],
            projected_v: vec![0.0; la * s * da],
            token_stride,
            par: kernels::par(threads),
            parallel: threads > 1,
        })
    }

    /// Tokens of the fused cache.
    pub fn tokens(&self) -> usize {
        self.hub.num_tokens() as usize
    }

    /// The shape of the docked view (`dock_at = "hub"`): `L_a` layers of fused K̃ and Ṽ, each
    /// `[S_v, D'_a]`, on the hub's token grid, with no context section and no RoPE layout left
    /// to undo (re-rotation is part of the docking).
    pub fn docked_shape(&self) -> KvShape {
        docked_shape_of(
            &self.hub,
            self.cfg.num_layers,
            self.cfg.num_heads as u32,
            self.cfg.head_dim as u32,
        )
    }

    /// Docks `kv` (into the head's `fused_k`, `fused_v`, `[L_a, S_v, D'_a]` each) and writes
    /// the result into `docked`, a payload of [`Dock::docked_shape`]'s layout: the dock
    /// process's half of a head with `dock_at = "hub"`.
    pub fn fuse_docked(
        &mut self,
        kv: &KvCache<'_>,
        fused_k: &mut [f32],
        fused_v: &mut [f32],
        docked: &mut [f32],
    ) {
        kernels::on_pool(|| self.fuse(kv, fused_k, fused_v));
        write_docked(&self.docked_shape(), fused_k, fused_v, docked);
    }

    /// Reads a docked view back into `fused_k`, `fused_v`: the head's half.
    pub fn read_docked(
        &self,
        docked: &KvCache<'_>,
        fused_k: &mut [f32],
        fused_v: &mut [f32],
    ) -> Result<(), super::docked::DockedViewError> {
        read_docked(docked, fused_k, fused_v)
    }

    pub fn fused_len(&self) -> usize {
        self.cfg.num_layers * self.tokens() * self.cfg.width()
    }

    /// Steps 4 and 5 on the mixed keys of every head layer.
    fn norm_and_rerotate(&self, fused_k: &mut [f32]) {
        let (s, da) = (self.tokens(), self.cfg.width());
        for (j, kj) in fused_k.chunks_exact_mut(s * da).enumerate() {
            rms_norm_inplace(kj, da, self.cfg.eps, &self.norm_k[j * da..(j + 1) * da]);
            if self.cfg.rope_align {
                self.rope1d.apply(kj, self.cfg.num_heads);
            }
        }
    }

    /// The fast path: fills `fused_k`, `fused_v` (`[L_a, S_v, D'_a]` each) from the cache in place.
    pub fn fuse(&mut self, kv: &KvCache<'_>, fused_k: &mut [f32], fused_v: &mut [f32]) {
        kernels::on_pool(|| self.fuse_on_pool(kv, fused_k, fused_v));
    }

    fn fuse_on_pool(&mut self, kv: &KvCache<'_>, fused_k: &mut [f32], fused_v: &mut [f32]) {
        self.mix_on_pool(kv);
        self.project_and_gather(fused_k, fused_v);
    }

    /// Step one of the fast path on its own: the layer mix into the mixed matrices (for the
    /// benchmarks that time the stages apart).
    pub fn mix(&mut self, kv: &KvCache<'_>) {
        kernels::on_pool(|| self.mix_on_pool(kv));
    }

    fn mix_on_pool(&mut self, kv: &KvCache<'_>) {
        let (s, dv) = (self.tokens(), self.hub.kv_dim() as usize);
        let (section, stride) = (s * dv, self.token_stride);
        let payload = kv.values();
        let undo = &self.undo_factors;
        let stream = self.stream_mix;
        // Token t of every mixed matrix: [H_a·L_a, D'_v] = A · [K̂_0[t]; …; K̂_{L_v−1}[t]], the
        // layers' rows read where they lie, 2·S_v·D'_v apart; for K the RoPE undone in registers.
        let mix = |offset: usize, mixed: &mut InputRows, rope: bool| {
            for t in 0..s {
                let rot = rope.then(|| PairRotation {
                    cos: &undo.0[t * dv..(t + 1) * dv],
                    sin: &undo.1[t * dv..(t + 1) * dv],
                });
                let block = t * stride..(t + 1) * stride;
                let out = mixed.mix_out(block);
                let x = payload.slice(offset + t * dv..payload.len());
                mix_rows(&self.layer_mix, x, 2 * section, dv, rot, out, dv, stream);
            }
        };
        let rope = self.cfg.rope_align;
        let (mixed_k, mixed_v) = (&mut self.mixed_k, &mut self.mixed_v);
        if self.parallel {
            rayon::join(|| mix(0, mixed_k, rope), || mix(section, mixed_v, false));
        } else {
            mix(0, mixed_k, rope);
            mix(section, mixed_v, false);
        }
    }

    /// Steps two to five of the fast path on the mixed matrices: the projections per head, then
    /// each fused row gathered, normed and re-rotated.
    fn project_and_gather(&mut self, fused_k: &mut [f32], fused_v: &mut [f32]) {
        let (s, dv, da, d) = (
            self.tokens(),
            self.hub.kv_dim() as usize,
            self.cfg.width(),
            self.cfg.head_dim,
        );
        let (ha, la) = (self.cfg.num_heads, self.cfg.num_layers);
        let stride = self.token_stride;
        // K̃_j[:, h] = mixed_{h,j} · W[h rows]ᵀ into head h's own [S_v, D_a] block: the threads
        // split the heads (each weight read once; splitting the tokens had both threads read
        // every weight, and measured 1.03-1.16x as long).
        let project = |(hj, out): (usize, &mut [f32]), mixed: &InputRows, w: &[Weight]| {
            let rows = hj * dv..(s - 1) * stride + (hj + 1) * dv;
            w[hj / la].matmul_input((mixed, rows, stride), s, None, out, d, Par::Seq);
        };
        let (mk, mv, wk, wv) = (&self.mixed_k, &self.mixed_v, &self.w_k, &self.w_v);
        let (pk, pv) = (&mut self.projected_k, &mut self.projected_v);
        if self.parallel {
            pk.par_chunks_mut(s * d)
                .enumerate()
                .map(|p| (p, true))
                .chain(pv.par_chunks_mut(s * d).enumerate().map(|p| (p, false)))
                .with_max_len(1)
                .for_each(|(p, is_k)| {
                    if is_k {
                        project(p, mk, wk)
                    } else {
                        project(p, mv, wv)
                    }
                });
        } else {
            pk.chunks_mut(s * d)
                .enumerate()
                .for_each(|p| project(p, mk, wk));
            pv.chunks_mut(s * d)
                .enumerate()
                .for_each(|p| project(p, mv, wv));
        }
        // Each fused row gathered from the heads' blocks; a key row then normed (step 4) and
        // re-rotated (step 5) while it is in cache.
        let (eps, norm_k, rope1d) = (self.cfg.eps, &self.norm_k, &self.rope1d);
        let rerotate = self.cfg.rope_align;
        for (proj, out, is_k) in [
            (&self.projected_k, &mut *fused_k, true),
            (&self.projected_v, &mut *fused_v, false),
        ] {
            kernels::split_rows(out, da, self.parallel, |r0, rows| {
                for (i, row) in rows.chunks_exact_mut(da).enumerate() {
                    let (j, t) = ((r0 + i) / s, (r0 + i) % s);
                    for h in 0..ha {
                        let src = ((h * la + j) * s + t) * d;
                        row[h * d..(h + 1) * d].copy_from_slice(&proj[src..src + d]);
                    }
                    if is_k {
                        rms_norm_inplace(row, da, eps, &norm_k[j * da..(j + 1) * da]);
                        if rerotate {
                            rope1d.apply_row(t, row);
                        }
                    }
                }
            });
        }
    }

    /// The literal definition, in the order of docs/design.md §5.2 (allocates: a reference, not a hot path).
    pub fn fuse_literal(&self, kv: &KvCache<'_>, fused_k: &mut [f32], fused_v: &mut [f32]) {
        let (s, dv, da, d) = (
            self.tokens(),
            self.hub.kv_dim() as usize,
            self.cfg.width(),
            self.cfg.head_dim,
        );
        let (ha, la, lv) = (
            self.cfg.num_heads,
            self.cfg.num_layers,
            self.hub.num_layers as usize,
        );
        fused_k.fill(0.0);
        fused_v.fill(0.0);
        let (w_k, w_v) = (self.w_rows(&self.w_k), self.w_rows(&self.w_v));
        let project = |x: &[f32], w: &[f32]| -> Vec<f32> {
            let mut y = vec![0.0; s * da];
            let dst = MatMut::from_row_major_slice_mut(&mut y, s, da);
            let w = MatRef::from_row_major_slice(w, da, dv);
            matmul(
                dst,
                Accum::Replace,
                MatRef::from_row_major_slice(x, s, dv),
                w.transpose(),
                1.0f32,
                self.par,
            );
            kernels::simd::clear_upper_state();
            y
        };
        for l in 0..lv {
            // 1. Undo the 3D RoPE; 2. channel mixing.
            let mut kc = kv.k(l).to_f32_vec();
            if self.cfg.rope_align {
                self.rope3d.undo(&mut kc, self.hub.num_heads as usize);
            }
            let kbar = project(&kc, &w_k);
            let vbar = project(&kv.v(l).to_f32_vec(), &w_v);
            // 3. Layer mixing per action head.
            for h in 0..ha {
                for j in 0..la {
                    let coef = self.layer_mix.values()[(h * la + j) * lv + l];
                    for t in 0..s {
                        for c in h * d..(h + 1) * d {
                            fused_k[(j * s + t) * da + c] += coef * kbar[t * da + c];
                            fused_v[(j * s + t) * da + c] += coef * vbar[t * da + c];
                        }
                    }
                }
            }
        }
        // 4. Key norm; 5. re-rotation.
        self.norm_and_rerotate(fused_k);
    }

    /// `W [D'_a, D'_v]` row-major from its per-head panels.
    fn w_rows(&self, heads: &[Weight]) -> Vec<f32> {
        heads.iter().flat_map(Weight::to_row_major).collect()
    }

    /// Bytes of the mixed matrices of K and V in their dtype (f32, or bf16 at bf16 precision):
    /// each written once and read once a frame.
    pub fn mixed_bytes(&self) -> usize {
        let (ha, la) = (self.cfg.num_heads, self.cfg.num_layers);
        let values = 2 * ha * la * self.tokens() * self.hub.kv_dim() as usize;
        values * self.mixed_k.value_bytes()
    }

    /// Bytes of `dock.w_k` and `dock.w_v`.
    pub fn weight_bytes(&self) -> usize {
        self.w_k.iter().chain(&self.w_v).map(Weight::bytes).sum()
    }

    /// FLOPs of the fast path: the two layer-mix GEMMs and the per-head projections.
    pub fn flops_fast(&self) -> f64 {
        let (s, dv, da) = (
            self.tokens() as f64,
            self.hub.kv_dim() as f64,
            self.cfg.width() as f64,
        );
        let (ha, la, lv) = (
            self.cfg.num_heads as f64,
            self.cfg.num_layers as f64,
            self.hub.num_layers as f64,
        );
        2.0 * (2.0 * ha * la * lv * s * dv) + 2.0 * (2.0 * ha * la * s * dv * (da / ha))
    }

    /// FLOPs of the literal path: channel mixing of every layer, then the layer mix.
    pub fn flops_literal(&self) -> f64 {
        let (s, dv, da) = (
            self.tokens() as f64,
            self.hub.kv_dim() as f64,
            self.cfg.width() as f64,
        );
        let (la, lv) = (self.cfg.num_layers as f64, self.hub.num_layers as f64);
        2.0 * (2.0 * lv * s * dv * da) + 2.0 * (2.0 * lv * la * s * da)
    }
}
