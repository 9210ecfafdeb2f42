//! Literal f64 references of docs/design.md §4's formulas, written straight from the text with plain
//! loops: the one reference that every optimized kernel and every forward in the workspace is
//! tested against (this crate's unit tests, the hub's and the heads' reference tests). Built for
//! tests only (`cfg(test)`, or the `reference` feature that the other crates' dev-dependencies
//! turn on).

/// `x` widened to f64.
pub fn f64s(x: &[f32]) -> Vec<f64> {
    x.iter().map(|&v| f64::from(v)).collect()
}

/// The parity measure of docs/design.md §11: `max |a − b| / max |b|` (0 when both are all zero).
pub fn max_rel(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(
        got.len(),
        want.len(),
        "max_rel: {} values against {}",
        got.len(),
        want.len()
    );
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((f64::from(*g) - w).abs()));
    if scale == 0.0 {
        err
    } else {
        err / scale
    }
}

/// `x [rows, in] · Wᵀ + b` with `W [out, in]` (PyTorch's layout); `b` empty: no bias.
pub fn linear(x: &[f64], rows: usize, w: &[f64], b: &[f64], out: usize) -> Vec<f64> {
    let inp = w.len().checked_div(out).unwrap_or(0);
    assert!(
        b.is_empty() || b.len() == out,
        "bias of {} for {out} outputs",
        b.len()
    );
    let mut y = vec![0.0; rows * out];
    for r in 0..rows {
        for o in 0..out {
            let mut acc = if b.is_empty() { 0.0 } else { b[o] };
            for i in 0..inp {
                acc += x[r * inp + i] * w[o * inp + i];
            }
            y[r * out + o] = acc;
        }
    }
    y
}

/// LayerNorm without affine over rows of `dim`.
pub fn layer_norm(x: &[f64], dim: usize, eps: f64) -> Vec<f64> {
    let mut y = x.to_vec();
    for row in y.chunks_mut(dim) {
        let mean = row.iter().sum::<f64>() / dim as f64;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / dim as f64;
        for v in row.iter_mut() {
            *v = (*v - mean) / (var + eps).sqrt();
        }
    }
    y
}

/// `LN(x)·w + b`.
pub fn layer_norm_affine(x: &[f64], dim: usize, eps: f64, w: &[f64], b: &[f64]) -> Vec<f64> {
    let mut y = layer_norm(x, dim, eps);
    for row in y.chunks_mut(dim) {
        for i in 0..dim {
            row[i] = row[i] * w[i] + b[i];
        }
    }
    y
}

/// `LN(x)·(1 + scale) + shift`.
pub fn layer_norm_modulated(
    x: &[f64],
    dim: usize,
    eps: f64,
    shift: &[f64],
    scale: &[f64],
) -> Vec<f64> {
    let mut y = layer_norm(x, dim, eps);
    for row in y.chunks_mut(dim) {
        for i in 0..dim {
            row[i] = row[i] * (1.0 + scale[i]) + shift[i];
        }
    }
    y
}

/// RMSNorm over rows of `dim`, in place: `x / sqrt(mean(x²) + eps) · w`.
pub fn rms_norm(x: &mut [f64], dim: usize, eps: f64, w: &[f64]) {
    for row in x.chunks_mut(dim) {
        let ms = row.iter().map(|v| v * v).sum::<f64>() / dim as f64;
        for (v, g) in row.iter_mut().zip(w) {
            *v = *v / (ms + eps).sqrt() * g;
        }
    }
}

/// GELU, tanh approximation.
pub fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
}

/// SiLU.
pub fn silu(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}

/// Softmax of one row.
pub fn softmax(row: &[f64]) -> Vec<f64> {
    let m = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = row.iter().map(|l| (l - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

/// Rotates pair `(2r, 2r+1)` of `x` at `at` by `angle`.
fn rotate(x: &mut [f64], at: usize, angle: f64) {
    let (a, b) = (x[at], x[at + 1]);
    x[at] = a * angle.cos() - b * angle.sin();
    x[at + 1] = a * angle.sin() + b * angle.cos();
}

/// 1D RoPE of docs/design.md §4 over rows `[heads·hd]` at `positions` (one per row).
pub fn rope_1d(x: &mut [f64], positions: &[f64], heads: usize, hd: usize, theta: f64) {
    for (r, p) in positions.iter().enumerate() {
        for h in 0..heads {
            for i in 0..hd / 2 {
                let angle = p * theta.powf(-2.0 * i as f64 / hd as f64);
                rotate(x, r * heads * hd + h * hd + 2 * i, angle);
            }
        }
    }
}

/// 3D RoPE of docs/design.md §4 over the tokens of `grid` (f, h, w) row-major.
pub fn rope_3d(x: &mut [f64], grid: [usize; 3], heads: usize, hd: usize, theta: f64) {
    let d_hw = hd / 3;
    let d_t = hd - 2 * d_hw;
    for tok in 0..grid.iter().product() {
        let (t, h, w) = (
            tok / (grid[1] * grid[2]),
            (tok / grid[2]) % grid[1],
            tok % grid[2],
        );
        for head in 0..heads {
            for r in 0..hd / 2 {
                let angle = if r < d_t / 2 {
                    t as f64 * theta.powf(-2.0 * r as f64 / d_t as f64)
                } else if r < d_t / 2 + d_hw / 2 {
                    h as f64 * theta.powf(-2.0 * (r - d_t / 2) as f64 / d_hw as f64)
                } else {
                    w as f64 * theta.powf(-2.0 * (r - d_t / 2 - d_hw / 2) as f64 / d_hw as f64)
                };
                rotate(x, tok * heads * hd + head * hd + 2 * r, angle);
            }
        }
    }
}

/// Multi-head attention: per head `softmax(q·kᵀ / sqrt(hd))·v`; `q [sq, heads·hd]`,
/// `k, v [sk, heads·hd]`.
pub fn attention(
    q: &[f64],
    k: &[f64],
    v: &[f64],
    sq: usize,
    sk: usize,
    heads: usize,
    hd: usize,
) -> Vec<f64> {
    let w = heads * hd;
    let mut out = vec![0.0; sq * w];
    for h in 0..heads {
        for i in 0..sq {
            let logits: Vec<f64> = (0..sk)
                .map(|j| {
                    (0..hd)
                        .map(|c| q[i * w + h * hd + c] * k[j * w + h * hd + c])
                        .sum::<f64>()
                        / (hd as f64).sqrt()
                })
                .collect();
            let p = softmax(&logits);
            for c in 0..hd {
                out[i * w + h * hd + c] = (0..sk).map(|j| p[j] * v[j * w + h * hd + c]).sum();
            }
        }
    }
    out
}
