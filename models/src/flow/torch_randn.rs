//! `torch.randn(shape, generator=torch.Generator("cpu").manual_seed(seed))` in f32, value for
//! value, so that a head fed the authors' seed samples from the authors' noise (docs/design.md §13;
//! their sampler draws `torch.randn((1, H, A))` from seed 42).
//!
//! What PyTorch's CPU generator does (ATen: `CPUGeneratorImpl`, `DistributionTemplates.h`,
//! `DistributionKernels.cpp`, and `avx_mathfun.h` for the vectorized logarithm and sine/cosine):
//! - the engine is MT19937 seeded with the seed's low 32 bits (Knuth's initializer);
//! - a tensor of at least 16 values is filled with uniforms `(u32 & 2^24−1)·2^−24`, then turned
//!   into normals 16 at a time by Box–Muller (`u1 = 1 − x[j]`, `u2 = x[j + 8]`, `r =
//!   sqrt(−2·log u1)`, `θ = 2π·u2`, `x[j] = r·cos θ`, `x[j + 8] = r·sin θ`); when the length is not a
//!   multiple of 16 the last 16 values are drawn anew and transformed again. On x86 builds with
//!   AVX2 the logarithm and the sine/cosine are Cephes-style polynomials in f32, whose
//!   multiply-adds the compiler fused (one rounding each);
//! - a tensor of fewer than 16 values draws f64 normals one at a time from pairs of 53-bit
//!   uniforms (`r = sqrt(−2·log1p(−u2))`, `θ = 2π·u1`; the sine half kept for the next value).
//!
//! Checked value for value against the real `torch.randn` (`tests/data/checkpoints/fasterwam/
//! torch_randn_cpu.safetensors`: seeds 0, 42, 1234 and 2³¹ + 5; 15, 16, 17, 56, 224 and 448
//! values). The scalar build of PyTorch (no AVX2 kernel) rounds its `logf`/`cosf`/`sinf`
//! differently, within an ulp of these.

/// PyTorch's `at::mt19937`.
struct Mt19937 {
    state: [u32; 624],
    next: usize,
}

impl Mt19937 {
    fn new(seed: u64) -> Self {
        let mut state = [0u32; 624];
        state[0] = seed as u32;
        for j in 1..624 {
            let prev = state[j - 1];
            state[j] = 1_812_433_253u32
                .wrapping_mul(prev ^ (prev >> 30))
                .wrapping_add(j as u32);
        }
        Self { state, next: 624 }
    }

    fn next_u32(&mut self) -> u32 {
        if self.next >= 624 {
            for k in 0..624 {
                let y = (self.state[k] & 0x8000_0000) | (self.state[(k + 1) % 624] & 0x7fff_ffff);
                let mag = if y & 1 == 1 { 0x9908_b0df } else { 0 };
                self.state[k] = self.state[(k + 397) % 624] ^ (y >> 1) ^ mag;
            }
            self.next = 0;
        }
        let mut y = self.state[self.next];
        self.next += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// `uniform_real_distribution<float>(0, 1)`: 24 random bits.
    fn uniform_f32(&mut self) -> f32 {
        (self.next_u32() & 0x00ff_ffff) as f32 * (1.0 / 16_777_216.0)
    }

    /// `uniform_real_distribution<double>(0, 1)`: 53 of two draws' bits (the first the high word).
    fn uniform_f64(&mut self) -> f64 {
        let hi = u64::from(self.next_u32());
        let lo = u64::from(self.next_u32());
        (((hi << 32) | lo) & ((1 << 53) - 1)) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }
}

// The polynomials' constants are written as `avx_mathfun.h` writes them.
#[allow(clippy::excessive_precision)]
/// `log256_ps` of `avx_mathfun.h` on one lane, its multiply-adds fused as PyTorch's build has them.
fn log_ps(x: f32) -> f32 {
    let x = x.max(f32::from_bits(0x0080_0000));
    let exponent = (x.to_bits() >> 23) as i32 - 0x7f;
    let mut x = f32::from_bits((x.to_bits() & !0x7f80_0000) | 0.5f32.to_bits());
    let mut e = exponent as f32 + 1.0;
    let below = x < std::f32::consts::FRAC_1_SQRT_2;
    let tmp = if below { x } else { 0.0 };
    x -= 1.0;
    e -= if below { 1.0 } else { 0.0 };
    x += tmp;
    let z = x * x;
    let mut y = 7.037_683_6e-2f32;
    for p in [
        -1.151_461e-1f32,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_4e-1,
        -2.499_999_4e-1,
        3.333_333_1e-1,
    ] {
        y = y.mul_add(x, p);
    }
    y *= x;
    y = y.mul_add(z, e * -2.121_944_4e-4);
    y = (-z).mul_add(0.5, y);
    e.mul_add(0.693_359_4, x + y)
}

#[allow(clippy::excessive_precision)]
/// `sincos256_ps` of `avx_mathfun.h` on one lane: `(sin x, cos x)`.
fn sincos_ps(x: f32) -> (f32, f32) {
    let sign_in = x.to_bits() & 0x8000_0000;
    let mut x = x.abs();
    let j = (((x * 1.273_239_5f32) as i32) + 1) & !1;
    let y = j as f32;
    let swap_sin = ((j & 4) as u32) << 29;
    let sin_poly_first = j & 2 == 0;
    x = y.mul_add(-0.785_156_25, x);
    x = y.mul_add(-2.418_756_5e-4, x);
    x = y.mul_add(-3.774_895e-8, x);
    let sign_cos = ((!(j - 2) & 4) as u32) << 29;
    let sign_sin = sign_in ^ swap_sin;
    let z = x * x;
    let mut c = 2.443_315_7e-5f32;
    c = c.mul_add(z, -1.388_731_6e-3);
    c = c.mul_add(z, 4.166_664_6e-2);
    c *= z;
    c = c.mul_add(z, -(z * 0.5));
    c += 1.0;
    let mut s = -1.951_529_6e-4f32;
    s = s.mul_add(z, 8.332_161e-3);
    s = s.mul_add(z, -1.666_665_5e-1);
    s *= z;
    s = s.mul_add(x, x);
    let (sin, cos) = if sin_poly_first { (s, c) } else { (c, s) };
    (
        f32::from_bits(sin.to_bits() ^ sign_sin),
        f32::from_bits(cos.to_bits() ^ sign_cos),
    )
}

/// Box–Muller on 16 uniforms in place (PyTorch's AVX2 `normal_fill_16`, mean 0, std 1).
fn normal_fill_16(x: &mut [f32]) {
    let two_pi = (2.0 * std::f64::consts::PI) as f32;
    for j in 0..8 {
        let u1 = 1.0 - x[j];
        let radius = (-2.0 * log_ps(u1)).sqrt();
        let (sin, cos) = sincos_ps(two_pi * x[j + 8]);
        x[j] = radius * cos;
        x[j + 8] = radius * sin;
    }
}

/// Fills `out` as `torch.randn(out.len(), generator=torch.Generator("cpu").manual_seed(seed))`
/// (any shape: PyTorch fills a contiguous tensor in order).
pub fn torch_randn(seed: u64, out: &mut [f32]) {
    let mut g = Mt19937::new(seed);
    let n = out.len();
    if n >= 16 {
        for v in out.iter_mut() {
            *v = g.uniform_f32();
        }
        for chunk in out.chunks_exact_mut(16) {
            normal_fill_16(chunk);
        }
        if !n.is_multiple_of(16) {
            let tail = &mut out[n - 16..];
            for v in tail.iter_mut() {
                *v = g.uniform_f32();
            }
            normal_fill_16(tail);
        }
        return;
    }
    let mut cached: Option<f64> = None;
    for v in out.iter_mut() {
        *v = match cached.take() {
            Some(s) => s as f32,
            None => {
                let u1 = g.uniform_f64();
                let u2 = g.uniform_f64();
                let r = (-2.0 * (-u2).ln_1p()).sqrt();
                let theta = 2.0 * std::f64::consts::PI * u1;
                cached = Some(r * theta.sin());
                (r * theta.cos()) as f32
            }
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference engine's first outputs for seed 5489 (C++'s `std::mt19937` default seed:
    /// the 10000th output is 4123659995, [rand.predef]).
    #[test]
    fn the_engine_is_mt19937() {
        let mut g = Mt19937::new(5489);
        let mut last = 0;
        for _ in 0..10_000 {
            last = g.next_u32();
        }
        assert_eq!(last, 4_123_659_995);
    }

    /// Every tensor of the fixture, value for value (bits), from its name's seed and length.
    #[test]
    fn equals_the_real_torch_randn() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/data/checkpoints/fasterwam/torch_randn_cpu.safetensors");
        let c = checkpoint::Checkpoint::open(&path).unwrap();
        let mut names = c.names();
        names.sort();
        assert_eq!(names.len(), 28, "{names:?}");
        for name in names {
            let (_, want) = c.tensor_any_shape(name).unwrap();
            let seed: u64 = name
                .strip_prefix("seed")
                .and_then(|r| r.split('_').next())
                .and_then(|s| s.parse().ok())
                .unwrap();
            let mut got = vec![0.0f32; want.len()];
            torch_randn(seed, &mut got);
            let bad = got
                .iter()
                .zip(&want)
                .filter(|(g, w)| g.to_bits() != w.to_bits())
                .count();
            assert_eq!(bad, 0, "{name}: {bad} of {} values differ", want.len());
        }
    }

    #[test]
    fn polynomials_stay_near_libm() {
        for i in 1..2000 {
            let x = i as f32 / 2000.0;
            assert!(
                (log_ps(x) - x.ln()).abs() < 1e-6 * (1.0 + x.ln().abs()),
                "log {x}"
            );
            let t = x * 6.283_185_5;
            let (s, c) = sincos_ps(t);
            assert!(
                (s - t.sin()).abs() < 1e-6 && (c - t.cos()).abs() < 1e-6,
                "sincos {t}"
            );
        }
    }
}
