//! Building blocks shared by the hub and the heads, under the Wan2.2 / Fast-WAM tensor names.

use crate::Linear;
use checkpoint::{Init, WeightError, WeightSource};
use kernels::{act, embed, Par};

/// A norm weight `<name> [dim]` (init 1).
pub fn norm_weight(
    w: &mut dyn WeightSource,
    name: &str,
    dim: usize,
) -> Result<Vec<f32>, WeightError> {
    w.tensor(name, &[dim], Init::Const(1.0))
}

/// Attention projections `q, k, v: dim → width`, `o: width → dim`, with full-width q/k RMSNorm
/// weights (`<prefix>.{q,k,v,o}`, `<prefix>.norm_{q,k}.weight`).
pub struct AttnProjections {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub norm_q: Vec<f32>,
    pub norm_k: Vec<f32>,
}

impl AttnProjections {
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        dim: usize,
        width: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            q: Linear::load(w, &format!("{prefix}.q"), dim, width, true)?,
            k: Linear::load(w, &format!("{prefix}.k"), dim, width, true)?,
            v: Linear::load(w, &format!("{prefix}.v"), dim, width, true)?,
            o: Linear::load(w, &format!("{prefix}.o"), width, dim, true)?,
            norm_q: norm_weight(w, &format!("{prefix}.norm_q.weight"), width)?,
            norm_k: norm_weight(w, &format!("{prefix}.norm_k.weight"), width)?,
        })
    }
}

/// `FFN = Linear(dim→ffn) → GELU → Linear(ffn→dim)` (`<prefix>.0`, `<prefix>.2`).
pub struct FeedForward {
    pub up: Linear,
    pub down: Linear,
}

impl FeedForward {
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        dim: usize,
        ffn: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            up: Linear::load(w, &format!("{prefix}.0"), dim, ffn, true)?,
            down: Linear::load(w, &format!("{prefix}.2"), ffn, dim, true)?,
        })
    }

    /// `out [rows, dim]`; `hidden` holds `rows · ffn`.
    pub fn forward(&self, x: &[f32], rows: usize, hidden: &mut [f32], out: &mut [f32], par: Par) {
        self.up.forward(x, rows, hidden, par);
        let f = self.up.out_dim();
        kernels::split_rows(
            &mut hidden[..rows * f],
            f,
            kernels::is_parallel(par),
            |_, h| act::gelu_tanh_inplace(h),
        );
        self.down.forward(hidden, rows, out, par);
    }
}

/// `time_embedding = Linear(freq→dim) → SiLU → Linear(dim→dim)`; `time_projection = SiLU →
/// Linear(dim→6·dim)`.
pub struct TimeEmbedding {
    pub l0: Linear,
    pub l2: Linear,
    pub proj: Linear,
}

impl TimeEmbedding {
    pub fn load(
        w: &mut dyn WeightSource,
        freq_dim: usize,
        dim: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            l0: Linear::load(w, "time_embedding.0", freq_dim, dim, true)?,
            l2: Linear::load(w, "time_embedding.2", dim, dim, true)?,
            proj: Linear::load(w, "time_projection.1", dim, 6 * dim, true)?,
        })
    }

    /// `t_mod = time_projection(time_embedding(sinusoidal(freq_dim, τ)))`, `[6·dim]`.
    pub fn t_mod(&self, tau: f64) -> Vec<f32> {
        let mut f = vec![0.0; self.l0.in_dim()];
        embed::sinusoidal(self.l0.in_dim(), tau, &mut f);
        let mut h = vec![0.0; self.l0.out_dim()];
        self.l0.forward(&f, 1, &mut h, Par::Seq);
        act::silu_inplace(&mut h);
        let mut t = vec![0.0; self.l2.out_dim()];
        self.l2.forward(&h, 1, &mut t, Par::Seq);
        act::silu_inplace(&mut t);
        let mut out = vec![0.0; self.proj.out_dim()];
        self.proj.forward(&t, 1, &mut out, Par::Seq);
        out
    }
}

/// `text_embedding = Linear(text_dim→dim) → GELU → Linear(dim→dim)` (docs/design.md §5.1 step 3): the
/// hub's over the prompt and proprio rows, MoT's over the raw context section.
pub struct TextEmbedding {
    pub l0: Linear,
    pub l2: Linear,
}

impl TextEmbedding {
    pub fn load(
        w: &mut dyn WeightSource,
        text_dim: usize,
        dim: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            l0: Linear::load(w, "text_embedding.0", text_dim, dim, true)?,
            l2: Linear::load(w, "text_embedding.2", dim, dim, true)?,
        })
    }

    /// `out [rows, dim]`; `tmp` holds `rows·dim`.
    pub fn forward(&self, x: &[f32], rows: usize, tmp: &mut [f32], out: &mut [f32], par: Par) {
        let d = self.l0.out_dim();
        self.l0.forward(x, rows, tmp, par);
        kernels::split_rows(
            &mut tmp[..rows * d],
            d,
            kernels::is_parallel(par),
            |_, t| act::gelu_tanh_inplace(t),
        );
        self.l2.forward(tmp, rows, out, par);
    }
}

/// `x += g · y`, with the gate `g [dim]` broadcast over rows.
pub fn add_gated(x: &mut [f32], y: &[f32], g: &[f32]) {
    let d = g.len();
    for (xr, yr) in x.chunks_exact_mut(d).zip(y.chunks_exact(d)) {
        for i in 0..d {
            xr[i] += g[i] * yr[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t0_time_embedding_by_hand() {
        // freq 4, dim 2: sinusoidal(4, 0) = [1, 1, 0, 0].
        let l0 = Linear::new(
            &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0],
            Some(vec![0.0, -1.0]),
            4,
            2,
        );
        let l2 = Linear::new(&[1.0, 0.0, 0.0, 1.0], Some(vec![0.0, 0.0]), 2, 2);
        let proj = Linear::new(&[1.0; 24], Some(vec![0.5; 12]), 2, 12);
        let t = TimeEmbedding { l0, l2, proj }.t_mod(0.0);
        // h = [1, 1 + 0 - 1 = 0] -> silu -> [0.7310586, 0] -> identity -> silu -> [0.4993...]
        let s1 = 1.0f64 / (1.0 + (-1.0f64).exp());
        let s2 = s1 / (1.0 + (-s1).exp());
        let want = s2 + 0.0 + 0.5; // silu(0) = 0
        assert!(
            t.iter().all(|&v| (f64::from(v) - want).abs() < 1e-6),
            "{t:?} vs {want}"
        );
    }
}
