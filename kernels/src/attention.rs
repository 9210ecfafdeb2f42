//! Multi-head attention (docs/design.md §4): per head `softmax(q·kᵀ / sqrt(head_dim))·v`, bidirectional,
//! with a max-subtracted softmax. Keys and values may come in several segments (mixed-context
//! attention over `[k_action; K̃_video]`) without being concatenated. Heads run in parallel.

use crate::gemm::{matmul_packed_rows, PackedWeight};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// One block of key/value rows: `k`, `v` are `[rows, heads·head_dim]` with rows `stride` apart.
#[derive(Debug, Clone, Copy)]
pub struct KvSegment<'a> {
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub rows: usize,
    pub stride: usize,
}

/// Per-head scores and outputs, sized once for the largest call.
#[derive(Debug, Clone)]
pub struct AttentionScratch {
    heads: usize,
    head_dim: usize,
    max_q: usize,
    max_k: usize,
    scores: Vec<f32>,
    /// The logits of several key segments gathered into rows, for [`attention`].
    probs: Vec<f32>,
    out: Vec<f32>,
    /// Each head's queries, copied out for [`attention_packed`].
    q: Vec<f32>,
}

impl AttentionScratch {
    pub fn new(heads: usize, head_dim: usize, max_q: usize, max_k: usize) -> Self {
        Self {
            heads,
            head_dim,
            max_q,
            max_k,
            scores: vec![0.0; heads * max_q * max_k],
            probs: vec![0.0; heads * max_q * max_k],
            out: vec![0.0; heads * max_q * head_dim],
            q: vec![0.0; heads * max_q * head_dim],
        }
    }
}

/// `out [sq, heads·head_dim]` = attention of `q [sq, heads·head_dim]` (rows `q_stride` apart) over
/// the key/value `segments`. `parallel`: spread the heads over rayon's pool.
pub fn attention(
    q: &[f32],
    sq: usize,
    q_stride: usize,
    segments: &[KvSegment<'_>],
    out: &mut [f32],
    scratch: &mut AttentionScratch,
    parallel: bool,
) {
    let (heads, hd) = (scratch.heads, scratch.head_dim);
    let sk: usize = segments.iter().map(|s| s.rows).sum();
    assert!(
        sq <= scratch.max_q && sk <= scratch.max_k,
        "attention scratch too small: {sq}x{sk}"
    );
    let scale = 1.0 / (hd as f32).sqrt();
    // Each segment's scores are a contiguous [sq, rows] block: faer's small-matrix kernels
    // (nano-gemm) write past the end of a row-strided destination, so none is ever strided.
    let per_head = |h: usize, scores: &mut [f32], oh: &mut [f32], probs: &mut [f32]| {
        let scores = &mut scores[..sq * sk];
        let qh = MatRef::from_row_major_slice_with_stride(&q[h * hd..], sq, hd, q_stride);
        let mut off = 0;
        for seg in segments {
            let kh = MatRef::from_row_major_slice_with_stride(
                &seg.k[h * hd..],
                seg.rows,
                hd,
                seg.stride,
            );
            let dst = MatMut::from_row_major_slice_mut(
                &mut scores[off..off + sq * seg.rows],
                sq,
                seg.rows,
            );
            matmul(dst, Accum::Replace, qh, kh.transpose(), scale, Par::Seq);
            off += sq * seg.rows;
        }
        crate::simd::clear_upper_state();
        // One segment's block is the logits row-major already; several are gathered into
        // rows first, so that one softmax (`act::softmax_rows`) serves every attention.
        let probs = if segments.len() == 1 {
            crate::act::softmax_rows(scores, sk, 1.0);
            &*scores
        } else {
            let probs = &mut probs[..sq * sk];
            let mut off = 0;
            for seg in segments {
                for i in 0..sq {
                    probs[i * sk + off..i * sk + off + seg.rows].copy_from_slice(
                        &scores[off * sq + i * seg.rows..off * sq + (i + 1) * seg.rows],
                    );
                }
                off += seg.rows;
            }
            crate::act::softmax_rows(probs, sk, 1.0);
            &*probs
        };
        let mut off = 0;
        for (i, seg) in segments.iter().enumerate() {
            let ph = MatRef::from_row_major_slice_with_stride(&probs[off..], sq, seg.rows, sk);
            let vh = MatRef::from_row_major_slice_with_stride(
                &seg.v[h * hd..],
                seg.rows,
                hd,
                seg.stride,
            );
            let dst = MatMut::from_row_major_slice_mut(&mut oh[..sq * hd], sq, hd);
            let accum = if i == 0 { Accum::Replace } else { Accum::Add };
            matmul(dst, accum, ph, vh, 1.0f32, Par::Seq);
            off += seg.rows;
        }
        crate::simd::clear_upper_state();
    };
    let score_len = scratch.max_q * scratch.max_k;
    let s = &mut *scratch;
    let parallel = parallel && heads > 1;
    for_each_head(
        s.heads,
        parallel,
        &mut s.scores,
        &mut s.out,
        &mut s.probs,
        score_len,
        per_head,
    );
    gather_heads(scratch, sq, out);
}

/// One head's keys and values packed for the product kernel ([`crate::gemm`]): `K_h` as a
/// `[keys, head_dim]` weight (logits = q_h · K_hᵀ) and `V_hᵀ` as `[head_dim, keys]`
/// (out = P · V_h).
#[derive(Debug, Clone)]
struct PackedHead {
    k: PackedWeight,
    vt: PackedWeight,
}

/// Keys and values of every head packed once for [`attention_packed`], filled segment by
/// segment with [`PackedKv::write`]: a head packs the keys that stay fixed over its denoising
/// steps once per frame (the fused video cache) and rewrites only those that change every step
/// (its own). Why: at 32 queries the two products per head are too small for faer's kernels
/// (72 GFLOP/s at the paper shape), and the packed kernel needs its weight side re-laid anyway.
#[derive(Debug, Clone)]
pub struct PackedKv {
    heads: Vec<PackedHead>,
    head_dim: usize,
    keys: usize,
}

impl PackedKv {
    /// `keys` keys (all zero until written) of `heads` heads of `head_dim`.
    pub fn new(heads: usize, head_dim: usize, keys: usize) -> Self {
        let head = PackedHead {
            k: PackedWeight::zeros(keys, head_dim),
            vt: PackedWeight::zeros(head_dim, keys),
        };
        Self {
            heads: vec![head; heads],
            head_dim,
            keys,
        }
    }

    pub fn keys(&self) -> usize {
        self.keys
    }

    /// Keys and values `first..first + seg.rows` from `seg` (rows of `heads·head_dim`).
    pub fn write(&mut self, first: usize, seg: &KvSegment<'_>, parallel: bool) {
        let hd = self.head_dim;
        assert!(
            first + seg.rows <= self.keys,
            "keys {first}..{} of {}",
            first + seg.rows,
            self.keys
        );
        let pack = |(h, head): (usize, &mut PackedHead)| {
            if seg.rows > 0 {
                let k = &seg.k[h * hd..(seg.rows - 1) * seg.stride + (h + 1) * hd];
                head.k.set_rows(first, seg.rows, k, seg.stride);
            }
            for r in 0..seg.rows {
                let at = r * seg.stride + h * hd;
                head.vt.set_col(first + r, &seg.v[at..at + hd]);
            }
        };
        if parallel {
            self.heads.par_iter_mut().enumerate().for_each(pack);
        } else {
            self.heads.iter_mut().enumerate().for_each(pack);
        }
    }
}

/// [`attention`] over keys and values packed in a [`PackedKv`] (all its keys), on the packed
/// product kernel: per head, q_h is copied out (rows 128 floats apart, not a multiple of 4 KiB),
/// the logits `[sq, keys]` computed, softmax-ed in place (the `1/sqrt(head_dim)` scale folded
/// into the exponent: `exp((l − max)·scale)`, the same softmax since the scale is positive), and
/// multiplied by V_h.
pub fn attention_packed(
    q: &[f32],
    sq: usize,
    q_stride: usize,
    kv: &PackedKv,
    out: &mut [f32],
    scratch: &mut AttentionScratch,
    parallel: bool,
) {
    let (heads, hd, sk) = (scratch.heads, scratch.head_dim, kv.keys);
    assert!(
        kv.heads.len() == heads && kv.head_dim == hd,
        "packed keys of {} heads x {} for attention of {heads} x {hd}",
        kv.heads.len(),
        kv.head_dim
    );
    assert!(
        sq <= scratch.max_q && sk <= scratch.max_k,
        "attention scratch too small: {sq}x{sk}"
    );
    let scale = 1.0 / (hd as f32).sqrt();
    let per_head = |h: usize, scores: &mut [f32], oh: &mut [f32], qh: &mut [f32]| {
        let (scores, qh) = (&mut scores[..sq * sk], &mut qh[..sq * hd]);
        for (r, row) in qh.chunks_exact_mut(hd).enumerate() {
            row.copy_from_slice(&q[r * q_stride + h * hd..r * q_stride + (h + 1) * hd]);
        }
        let head = &kv.heads[h];
        matmul_packed_rows(qh, hd, sq, &head.k, None, scores, sk, Par::Seq);
        crate::act::softmax_rows(scores, sk, scale);
        matmul_packed_rows(
            scores,
            sk,
            sq,
            &head.vt,
            None,
            &mut oh[..sq * hd],
            hd,
            Par::Seq,
        );
    };
    let q_len = scratch.max_q * hd;
    let s = &mut *scratch;
    let parallel = parallel && heads > 1;
    for_each_head(
        s.heads,
        parallel,
        &mut s.scores,
        &mut s.out,
        &mut s.q,
        q_len,
        per_head,
    );
    gather_heads(scratch, sq, out);
}

/// `per_head(h, scores_h, out_h, third_h)` for every head `h`, on rayon's pool when `parallel`.
/// Each head owns its block of `scores` and `out` (their lengths over `heads`) and its
/// `third_len` values of `third`.
fn for_each_head(
    heads: usize,
    parallel: bool,
    scores: &mut [f32],
    out: &mut [f32],
    third: &mut [f32],
    third_len: usize,
    per_head: impl Fn(usize, &mut [f32], &mut [f32], &mut [f32]) + Sync,
) {
    let (score_len, out_len) = (scores.len() / heads, out.len() / heads);
    let call = |(h, ((s, o), t))| per_head(h, s, o, t);
    if parallel {
        scores
            .par_chunks_mut(score_len)
            .zip(out.par_chunks_mut(out_len))
            .zip(third.par_chunks_mut(third_len))
            .enumerate()
            .for_each(call);
    } else {
        scores
            .chunks_mut(score_len)
            .zip(out.chunks_mut(out_len))
            .zip(third.chunks_mut(third_len))
            .enumerate()
            .for_each(call);
    }
}

/// Each head's `[sq, head_dim]` output into its columns of `out [sq, heads·head_dim]`.
fn gather_heads(scratch: &AttentionScratch, sq: usize, out: &mut [f32]) {
    let (heads, hd) = (scratch.heads, scratch.head_dim);
    let (width, out_len) = (heads * hd, scratch.max_q * hd);
    for h in 0..heads {
        let oh = &scratch.out[h * out_len..];
        for r in 0..sq {
            out[r * width + h * hd..r * width + (h + 1) * hd]
                .copy_from_slice(&oh[r * hd..(r + 1) * hd]);
        }
    }
}

/// FLOPs of one attention call (the two matmuls).
pub fn attention_flops(sq: usize, sk: usize, heads: usize, head_dim: usize) -> f64 {
    4.0 * (sq * sk * heads * head_dim) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        sq: usize,
        sk: usize,
        heads: usize,
        hd: usize,
    ) -> Vec<f64> {
        use crate::reference::{attention, f64s};
        attention(&f64s(q), &f64s(k), &f64s(v), sq, sk, heads, hd)
    }

    /// [`reference`] over the keys and values of two segments, one after the other.
    fn reference_of_two(
        q: &[f32],
        (k1, v1): (&[f32], &[f32]),
        (k2, v2): (&[f32], &[f32]),
        sq: usize,
        heads: usize,
        hd: usize,
    ) -> Vec<f64> {
        let sk = (k1.len() + k2.len()) / (heads * hd);
        reference(q, &[k1, k2].concat(), &[v1, v2].concat(), sq, sk, heads, hd)
    }

    /// `n` test values, `sin((i + 0.5)·a)·2`.
    fn gen(n: usize, a: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + 0.5) * a).sin() * 2.0).collect()
    }

    #[test]
    fn segments_equal_one_concatenated_attention() {
        let (heads, hd, sq, s1, s2) = (3, 4, 5, 6, 7);
        let w = heads * hd;
        let q = gen(sq * w, 0.31);
        let (k1, v1) = (gen(s1 * w, 0.17), gen(s1 * w, 0.23));
        let (k2, v2) = (gen(s2 * w, 0.41), gen(s2 * w, 0.13));
        let want = reference_of_two(&q, (&k1, &v1), (&k2, &v2), sq, heads, hd);
        for parallel in [false, true] {
            let mut scratch = AttentionScratch::new(heads, hd, sq, s1 + s2);
            let mut out = vec![0.0; sq * w];
            let segs = [
                KvSegment {
                    k: &k1,
                    v: &v1,
                    rows: s1,
                    stride: w,
                },
                KvSegment {
                    k: &k2,
                    v: &v2,
                    rows: s2,
                    stride: w,
                },
            ];
            attention(&q, sq, w, &segs, &mut out, &mut scratch, parallel);
            for (a, b) in out.iter().zip(&want) {
                assert!((f64::from(*a) - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
    }

    /// Packed keys written segment by segment, then the first segment rewritten (a head's own
    /// keys change every step while the video's stay): equal to the reference each time. Sizes
    /// past one 32-key panel and one 512-key chunk, and a head_dim that is not a panel multiple.
    #[test]
    fn packed_keys_equal_the_reference_and_follow_rewrites() {
        for &(heads, hd, sq, s1, s2) in &[(3, 4, 5, 6, 7), (2, 40, 33, 32, 98), (1, 8, 3, 20, 600)]
        {
            let w = heads * hd;
            let q = gen(sq * w, 0.31);
            let (k2, v2) = (gen(s2 * w, 0.41), gen(s2 * w, 0.13));
            for parallel in [false, true] {
                let mut kv = PackedKv::new(heads, hd, s1 + s2);
                let mut scratch = AttentionScratch::new(heads, hd, sq, s1 + s2);
                kv.write(
                    s1,
                    &KvSegment {
                        k: &k2,
                        v: &v2,
                        rows: s2,
                        stride: w,
                    },
                    parallel,
                );
                for step in 0..2 {
                    let a = 0.1 + step as f32 * 0.05;
                    let (k1, v1) = (gen(s1 * w, 0.17 + a), gen(s1 * w, 0.23 + a));
                    kv.write(
                        0,
                        &KvSegment {
                            k: &k1,
                            v: &v1,
                            rows: s1,
                            stride: w,
                        },
                        parallel,
                    );
                    let want = reference_of_two(&q, (&k1, &v1), (&k2, &v2), sq, heads, hd);
                    let mut out = vec![f32::NAN; sq * w];
                    attention_packed(&q, sq, w, &kv, &mut out, &mut scratch, parallel);
                    for (a, b) in out.iter().zip(&want) {
                        assert!((f64::from(*a) - b).abs() < 1e-5, "{a} vs {b}");
                    }
                }
            }
        }
    }

    #[test]
    fn softmax_is_stable_for_large_logits() {
        let (heads, hd) = (1, 2);
        let q = [1000.0, 0.0];
        let k = [1000.0, 0.0, 999.0, 0.0];
        let v = [1.0, 0.0, 0.0, 1.0];
        let mut out = [0.0; 2];
        let mut scratch = AttentionScratch::new(heads, hd, 1, 2);
        attention(
            &q,
            1,
            2,
            &[KvSegment {
                k: &k,
                v: &v,
                rows: 2,
                stride: 2,
            }],
            &mut out,
            &mut scratch,
            false,
        );
        assert!(out.iter().all(|v| v.is_finite()));
        assert!(out[0] > 0.999 && out[1] < 1e-3, "{out:?}");
    }
}
