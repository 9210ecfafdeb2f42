//! `Linear(x) = x·Wᵀ + b` with W given `[out, in]` as in PyTorch, into a preallocated output.
//!
//! [`Linear`] keeps W packed for [`crate::gemm`] (32-feature panels, packed once at load);
//! [`matmul_xwt`] is the faer product for callers that hold W `[out, in]` in a slice.

use crate::bf16::{matmul_bf16, PackedBf16};
use crate::gemm::{matmul_packed, matmul_packed_rows, PackedWeight};
use crate::weights::{Init, WeightError, WeightSource};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// How a process holds its weights and multiplies (DESIGN §11; `[hub] precision`,
/// `[heads.NAME] precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Weights as bf16 (a BF16 file's values as they are, others rounded once while loading);
    /// products with bf16 operands and f32 sums; everything between products in f32.
    #[default]
    Bf16,
    /// Weights and products in f32.
    F32,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::Bf16 => "bf16",
            Precision::F32 => "f32",
        })
    }
}

/// A product's weight W `[out_dim, in_dim]`, packed once for its kernel family.
#[derive(Debug, Clone)]
pub enum Weight {
    /// For the f32 products ([`crate::gemm`]).
    F32(PackedWeight),
    /// For the bf16 products ([`crate::bf16`]).
    Bf16(PackedBf16),
}

impl Weight {
    /// Packs a row-major f32 `w [out_dim, in_dim]` at `precision` (bf16: rounded once).
    pub fn pack(w: &[f32], out_dim: usize, in_dim: usize, precision: Precision) -> Self {
        match precision {
            Precision::F32 => Weight::F32(PackedWeight::pack(w, out_dim, in_dim)),
            Precision::Bf16 => Weight::Bf16(PackedBf16::from_f32(w, out_dim, in_dim)),
        }
    }

    /// Loads tensor `name` of `shape` (its elements `[out_dim, in_dim]` row-major, e.g. a
    /// convolution's `[out, in, kt, kh, kw]`) at the source's precision: as bf16 the tensor comes
    /// as bf16 bits (a BF16 file's as they are), so no f32 copy of it is ever made.
    pub fn load(
        w: &mut dyn WeightSource,
        name: &str,
        shape: &[usize],
        (out_dim, in_dim): (usize, usize),
        init: Init,
    ) -> Result<Self, WeightError> {
        debug_assert_eq!(shape.iter().product::<usize>(), out_dim * in_dim);
        Ok(match w.precision() {
            Precision::F32 => Weight::F32(PackedWeight::pack(
                &w.tensor(name, shape, init)?,
                out_dim,
                in_dim,
            )),
            Precision::Bf16 => Weight::Bf16(PackedBf16::from_bits(
                &w.tensor_bf16(name, shape, init)?,
                out_dim,
                in_dim,
            )),
        })
    }

    pub fn in_dim(&self) -> usize {
        match self {
            Weight::F32(w) => w.in_dim(),
            Weight::Bf16(w) => w.in_dim(),
        }
    }

    pub fn out_dim(&self) -> usize {
        match self {
            Weight::F32(w) => w.out_dim(),
            Weight::Bf16(w) => w.out_dim(),
        }
    }

    pub fn precision(&self) -> Precision {
        match self {
            Weight::F32(_) => Precision::F32,
            Weight::Bf16(_) => Precision::Bf16,
        }
    }

    /// `W[o, i]`.
    pub fn get(&self, o: usize, i: usize) -> f32 {
        match self {
            Weight::F32(w) => w.get(o, i),
            Weight::Bf16(w) => w.get(o, i),
        }
    }

    /// W back as row-major f32 `[out_dim, in_dim]`.
    pub fn to_row_major(&self) -> Vec<f32> {
        match self {
            Weight::F32(w) => w.to_row_major(),
            Weight::Bf16(w) => {
                let (n, k) = (w.out_dim(), w.in_dim());
                (0..n * k).map(|i| w.get(i / k, i % k)).collect()
            }
        }
    }

    /// Bytes one product streams (no padding).
    pub fn bytes(&self) -> usize {
        match self {
            Weight::F32(w) => w.bytes(),
            Weight::Bf16(w) => w.bytes(),
        }
    }

    /// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` on the table's kernel of the weight's
    /// precision, x rows `x_stride` apart and out rows `out_stride` apart (out's other columns
    /// untouched).
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_rows(
        &self,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        bias: Option<&[f32]>,
        out: &mut [f32],
        out_stride: usize,
        par: Par,
    ) {
        match self {
            Weight::F32(w) if x_stride == w.in_dim() && out_stride == w.out_dim() => {
                matmul_packed(x, rows, w, bias, out, par)
            }
            #[rustfmt::skip]
            Weight::F32(w) => matmul_packed_rows(x, x_stride, rows, w, bias, out, out_stride, par),
            #[rustfmt::skip]
            Weight::Bf16(w) => matmul_bf16(x, x_stride, rows, w, bias, out, out_stride, par),
        }
    }
}

/// A dense layer.
#[derive(Debug, Clone)]
pub struct Linear {
    /// W `[out_dim, in_dim]`, packed for the product (it carries both dimensions).
    pub weight: Weight,
    pub bias: Option<Vec<f32>>,
}

impl Linear {
    /// An f32 layer from W `[out_dim, in_dim]` row-major and an optional bias `[out_dim]`.
    pub fn new(weight: &[f32], bias: Option<Vec<f32>>, in_dim: usize, out_dim: usize) -> Self {
        Self::with_precision(weight, bias, in_dim, out_dim, Precision::F32)
    }

    /// [`Linear::new`] at `precision`.
    pub fn with_precision(
        weight: &[f32],
        bias: Option<Vec<f32>>,
        in_dim: usize,
        out_dim: usize,
        precision: Precision,
    ) -> Self {
        assert!(bias.as_ref().is_none_or(|b| b.len() == out_dim));
        Self {
            weight: Weight::pack(weight, out_dim, in_dim, precision),
            bias,
        }
    }

    pub fn in_dim(&self) -> usize {
        self.weight.in_dim()
    }

    pub fn out_dim(&self) -> usize {
        self.weight.out_dim()
    }

    /// Loads `<prefix>.weight [out, in]` (at the source's precision) and (with `bias`)
    /// `<prefix>.bias [out]` (f32); seeded init is PyTorch's default (uniform ±1/sqrt(in) for
    /// both).
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<Self, WeightError> {
        let bound = 1.0 / (in_dim as f32).sqrt();
        let weight = Weight::load(
            w,
            &format!("{prefix}.weight"),
            &[out_dim, in_dim],
            (out_dim, in_dim),
            Init::Uniform(bound),
        )?;
        let bias = if bias {
            Some(w.tensor(&format!("{prefix}.bias"), &[out_dim], Init::Uniform(bound))?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ + b`, no allocation.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut [f32], par: Par) {
        let (k, n) = (self.in_dim(), self.out_dim());
        self.weight
            .matmul_rows(x, k, rows, self.bias.as_deref(), out, n, par);
    }

    /// FLOPs of one forward over `rows` rows (multiply-adds count 2).
    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * rows as f64 * self.in_dim() as f64 * self.out_dim() as f64
    }
}

/// `out_i = x · W_iᵀ + b_i` for several layers of one input (the q, k, v projections): in bf16
/// x is rounded and packed once for all of them ([`crate::bf16::matmul_bf16_shared`]); in f32,
/// or with mixed precisions or widths, one product after the other. Allocates nothing.
pub fn forward_shared<const N: usize>(
    x: &[f32],
    rows: usize,
    layers: [(&Linear, &mut [f32]); N],
    par: Par,
) {
    let k = layers.first().map_or(0, |(l, _)| l.in_dim());
    let shared = layers
        .iter()
        .all(|(l, _)| matches!(l.weight, Weight::Bf16(_)) && l.in_dim() == k);
    if !shared {
        for (l, out) in layers {
            l.forward(x, rows, out, par);
        }
        return;
    }
    let mut outs = layers.map(|(l, out)| match &l.weight {
        Weight::Bf16(w) => crate::bf16::Out {
            w,
            bias: l.bias.as_deref(),
            out,
            stride: w.out_dim(),
        },
        Weight::F32(_) => unreachable!("checked above: every weight is bf16"),
    });
    crate::bf16::matmul_bf16_shared(x, k, rows, &mut outs, par);
}

/// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` for W `[out_dim, in_dim]` row-major in a
/// slice (the VAE's attention), through faer.
///
/// faer writes a column-major `[rows, out_dim]` result with W read in place; a row-major
/// destination would make it repack all of W on every call (measured: 98×3072×14336 at 140
/// GFLOP/s row-major against 190 column-major on 2 threads). So the product lands in a
/// per-thread scratch, column-major, and a blocked transpose writes `out` with the bias added.
/// The scratch grows to the largest product once and is reused: no allocation per frame.
#[allow(clippy::too_many_arguments)]
pub fn matmul_xwt(
    x: &[f32],
    rows: usize,
    w: &[f32],
    in_dim: usize,
    out_dim: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    par: Par,
) {
    debug_assert!(
        x.len() >= rows * in_dim && out.len() >= rows * out_dim && w.len() == in_dim * out_dim
    );
    let (m, n) = (rows, out_dim);
    SCRATCH.with(|cell| {
        let mut tmp = cell.borrow_mut();
        if tmp.len() < m * n {
            tmp.resize(m * n, 0.0);
        }
        let lhs = MatRef::from_row_major_slice(&x[..m * in_dim], m, in_dim);
        let w = MatRef::from_row_major_slice(w, n, in_dim);
        let dst = MatMut::from_column_major_slice_mut(&mut tmp[..m * n], m, n);
        matmul(dst, Accum::Replace, lhs, w.transpose(), 1.0f32, par);
        crate::simd::clear_upper_state();
        transpose_add_bias(&tmp[..m * n], m, n, bias, &mut out[..m * n]);
    });
}

thread_local! {
    /// The column-major product of [`Linear::forward`], reused across calls on this thread.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `out[r, c] = t[c·m + r] + b[c]` (row-major `out` from column-major `t`), in 32×32 tiles.
fn transpose_add_bias(t: &[f32], m: usize, n: usize, bias: Option<&[f32]>, out: &mut [f32]) {
    const B: usize = 32;
    for r0 in (0..m).step_by(B) {
        for c0 in (0..n).step_by(B) {
            for r in r0..(r0 + B).min(m) {
                let row = &mut out[r * n..(r + 1) * n];
                for c in c0..(c0 + B).min(n) {
                    row[c] = t[c * m + r] + bias.map_or(0.0, |b| b[c]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_plain_loops() {
        for (rows, i, o) in [(5, 7, 3), (40, 9, 70), (1, 4, 33)] {
            check(rows, i, o);
        }
    }

    fn check(rows: usize, i: usize, o: usize) {
        let weight: Vec<f32> = (0..o * i).map(|v| (v as f32 * 0.37).sin()).collect();
        let bias: Vec<f32> = (0..o).map(|c| c as f32 * 0.25 - 1.0).collect();
        let l = Linear::new(&weight, Some(bias.clone()), i, o);
        let x: Vec<f32> = (0..rows * i).map(|v| (v as f32 * 0.11).cos()).collect();
        let mut out = vec![0.0; rows * o];
        l.forward(&x, rows, &mut out, Par::Seq);
        for r in 0..rows {
            for c in 0..o {
                let want: f64 = (0..i)
                    .map(|k| f64::from(x[r * i + k]) * f64::from(weight[c * i + k]))
                    .sum::<f64>()
                    + f64::from(bias[c]);
                assert!((f64::from(out[r * o + c]) - want).abs() < 1e-5);
                let mut faer_out = vec![0.0; rows * o];
                matmul_xwt(
                    &x,
                    rows,
                    &weight,
                    i,
                    o,
                    Some(&bias),
                    &mut faer_out,
                    Par::Seq,
                );
                assert!((f64::from(faer_out[r * o + c]) - want).abs() < 1e-5);
            }
        }
    }
}
