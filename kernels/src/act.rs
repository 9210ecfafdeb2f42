//! Activations (docs/design.md §4), on an exp of our own: branch-free arithmetic that vectorizes, within
//! 2 ulp of `f32::exp` (tested), and free of libm's call overhead in the softmax and FFN loops.

/// `e^x` (Cephes' polynomial on a ln 2 range reduction). Inputs below −87.3 give 2^−126 instead of
/// a subnormal or 0: in a softmax after max subtraction that is still negligible.
#[inline]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding and subtracting rounds to the nearest integer (|v| < 2^22).
    const ROUND: f32 = 12_582_912.0;
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.376_26;
    // Plain comparisons, not `clamp`: its NaN rules block vectorization.
    #[allow(clippy::manual_clamp)]
    let x = if x < LO {
        LO
    } else if x > HI {
        HI
    } else {
        x
    };
    let v = x * LOG2E + ROUND;
    let k = v - ROUND;
    // The integer k sits in v's low mantissa bits: read it without a float → int conversion.
    let ki = (v.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = x - k * LN2_HI - k * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits((ki.wrapping_add(127) as u32) << 23)
}

/// `tanh(x) = sign(x)·(1 − 2 / (e^{2|x|} + 1))`: absolute error below 1e-7.
#[inline]
pub fn tanh(x: f32) -> f32 {
    let t = 1.0 - 2.0 / (exp(2.0 * x.abs()) + 1.0);
    t.copysign(x)
}

/// GELU, tanh approximation: `0.5·x·(1 + tanh(sqrt(2/π)·(x + 0.044715·x³)))`.
#[inline]
pub fn gelu_tanh(x: f32) -> f32 {
    const C: f32 = 0.797_884_6; // sqrt(2/π)
    0.5 * x * (1.0 + tanh(C * (x + 0.044_715 * x * x * x)))
}

/// SiLU: `x·sigmoid(x)`.
#[inline]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + exp(-x))
}

crate::table::multiversion! {
    activations:
    pub fn gelu_tanh_inplace / gelu_tanh_inplace_on(x: &mut [f32]) {
        for v in x {
            *v = gelu_tanh(*v);
        }
    }
}

crate::table::multiversion! {
    activations:
    pub fn silu_inplace / silu_inplace_on(x: &mut [f32]) {
        for v in x {
            *v = silu(*v);
        }
    }
}

crate::table::multiversion! {
    softmax:
    /// Softmax of every row of `x` (rows of `cols`) in place, of the logits times `scale > 0`:
    /// `exp((l − max)·scale) / Σ`, the max subtracted for stability (the same softmax as of
    /// `scale·l`, since the scale is positive).
    ///
    /// Why its own loops: a max or sum folded value by value is one dependency chain (4 cycles a
    /// value), and this crate is compiled for baseline x86-64 (SSE2); here max and sum keep 16
    /// independent lanes, and on CPUs with AVX-512 the same code runs compiled for it (the exp
    /// pass 16 wide).
    pub fn softmax_rows / softmax_rows_on(x: &mut [f32], cols: usize, scale: f32) {
        if cols == 0 {
            return;
        }
        for row in x.chunks_exact_mut(cols) {
            let m = lanes_max(row);
            for v in row.iter_mut() {
                *v = exp((*v - m) * scale);
            }
            let inv = 1.0 / lanes_sum(row);
            for v in row.iter_mut() {
                *v *= inv;
            }
        }
    }
}

/// The largest value (NaNs ignored), over 16 independent lanes.
#[inline(always)]
fn lanes_max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let chunks = x.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    acc.iter()
        .chain(rest)
        .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m })
}

/// The sum, over 16 independent lanes.
#[inline(always)]
fn lanes_sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let chunks = x.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_tanh_match_std() {
        let mut worst: f64 = 0.0;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((a - b) / b).abs());
            let (t, u) = (tanh(x) as f64, (x as f64).tanh());
            assert!((t - u).abs() < 2e-7, "tanh({x}) = {t}, want {u}");
            x += 0.0137;
        }
        assert!(worst < 2.5e-7, "exp: worst relative error {worst:e}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) < 1.2e-38 && exp(-1000.0) > 0.0);
        assert!(exp(1000.0).is_finite());
        assert_eq!(tanh(0.0), 0.0);
        assert!((tanh(30.0) - 1.0).abs() < 1e-7 && (tanh(-30.0) + 1.0).abs() < 1e-7);
    }

    #[test]
    fn against_hand_values() {
        // gelu_tanh(1) = 0.5 (1 + tanh(0.79788456 * 1.044715)) = 0.8411920
        assert!((gelu_tanh(1.0) - 0.841_192).abs() < 1e-6);
        assert_eq!(gelu_tanh(0.0), 0.0);
        assert!((gelu_tanh(-3.0) + 0.003_637_4).abs() < 1e-6);
        // silu(1) = 1 / (1 + e^-1) = 0.7310586
        assert!((silu(1.0) - 0.731_058_6).abs() < 1e-6);
        assert!((silu(-2.0) + 0.238_405_8).abs() < 1e-6);
    }
}
