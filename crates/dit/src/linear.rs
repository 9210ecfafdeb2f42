//! `Linear(x) = x·Wᵀ + b` with W stored `[out, in]` as in PyTorch, through faer into a
//! preallocated output.

use crate::weights::{Init, WeightError, WeightSource};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// A dense layer with its weights in f32.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out_dim, in_dim]`, row-major.
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    pub in_dim: usize,
    pub out_dim: usize,
}

impl Linear {
    /// Loads `<prefix>.weight [out, in]` and (with `bias`) `<prefix>.bias [out]`; seeded init is
    /// PyTorch's default (uniform ±1/sqrt(in) for both).
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<Self, WeightError> {
        let bound = 1.0 / (in_dim as f32).sqrt();
        let weight = w.tensor(
            &format!("{prefix}.weight"),
            &[out_dim, in_dim],
            Init::Uniform(bound),
        )?;
        let bias = if bias {
            Some(w.tensor(&format!("{prefix}.bias"), &[out_dim], Init::Uniform(bound))?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            in_dim,
            out_dim,
        })
    }

    /// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ + b`.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut [f32], par: Par) {
        debug_assert!(x.len() >= rows * self.in_dim && out.len() >= rows * self.out_dim);
        let lhs = MatRef::from_row_major_slice(&x[..rows * self.in_dim], rows, self.in_dim);
        let w = MatRef::from_row_major_slice(&self.weight, self.out_dim, self.in_dim);
        let dst =
            MatMut::from_row_major_slice_mut(&mut out[..rows * self.out_dim], rows, self.out_dim);
        matmul(dst, Accum::Replace, lhs, w.transpose(), 1.0f32, par);
        crate::simd::clear_upper_state();
        if let Some(b) = &self.bias {
            for row in out[..rows * self.out_dim].chunks_exact_mut(self.out_dim) {
                for (o, &bi) in row.iter_mut().zip(b) {
                    *o += bi;
                }
            }
        }
    }

    /// FLOPs of one forward over `rows` rows (multiply-adds count 2).
    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * rows as f64 * self.in_dim as f64 * self.out_dim as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_plain_loops() {
        let (rows, i, o) = (5, 7, 3);
        let l = Linear {
            weight: (0..o * i).map(|v| (v as f32 * 0.37).sin()).collect(),
            bias: Some(vec![0.5, -1.0, 2.0]),
            in_dim: i,
            out_dim: o,
        };
        let x: Vec<f32> = (0..rows * i).map(|v| (v as f32 * 0.11).cos()).collect();
        let mut out = vec![0.0; rows * o];
        l.forward(&x, rows, &mut out, Par::Seq);
        for r in 0..rows {
            for c in 0..o {
                let want: f64 = (0..i)
                    .map(|k| f64::from(x[r * i + k]) * f64::from(l.weight[c * i + k]))
                    .sum::<f64>()
                    + f64::from(l.bias.as_ref().unwrap()[c]);
                assert!((f64::from(out[r * o + c]) - want).abs() < 1e-5);
            }
        }
    }
}
