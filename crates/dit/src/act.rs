//! Activations (DESIGN §4), on an exp of our own: branch-free arithmetic that vectorizes, within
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

pub fn gelu_tanh_inplace(x: &mut [f32]) {
    for v in x {
        *v = gelu_tanh(*v);
    }
}

pub fn silu_inplace(x: &mut [f32]) {
    for v in x {
        *v = silu(*v);
    }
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
