//! The flow-matching sampler shared by the action expert and the MoT baseline (docs/design.md
//! §5.3): the shift schedule, the noise sources, the per-step modulations and the Euler step.

pub mod torch_randn;

use crate::modules::TimeEmbedding;
use checkpoint::Seeded;

/// The shift-s schedule: `σ_k = s·u_k / (1 + (s−1)·u_k)`, `u_k = 1 − k/N`, k = 0..N.
pub fn sigmas(steps: usize, shift: f64) -> Vec<f64> {
    (0..=steps)
        .map(|k| {
            let u = 1.0 - k as f64 / steps as f64;
            shift * u / (1.0 + (shift - 1.0) * u)
        })
        .collect()
}

/// Where a head's noise `x_0` comes from (`[heads.NAME] noise`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseSource {
    /// Seeded from (seed, frame sequence): every frame its own noise, every run the same.
    #[default]
    Seeded,
    /// `torch.randn((1, H, A), generator=torch.Generator("cpu").manual_seed(seed))`, the same
    /// for every frame, as the authors' evaluation draws it (docs/design.md §13; their seed is 42).
    Torch,
}

/// The noise of frame `seq` from `source` and the head's `seed`.
pub fn frame_noise(source: NoiseSource, seed: u64, seq: u64, out: &mut [f32]) {
    match source {
        NoiseSource::Seeded => seeded_noise(seed, seq, out),
        NoiseSource::Torch => torch_randn::torch_randn(seed, out),
    }
}

/// `x_0 ~ N(0, I)` for frame `seq`, seeded from (seed, seq) so that runs reproduce bit for bit.
pub fn seeded_noise(seed: u64, seq: u64, out: &mut [f32]) {
    // The generator's name `noise/<seq>`, written on the stack: a frame allocates nothing.
    let mut name = [0u8; 32];
    let mut cursor = std::io::Cursor::new(&mut name[..]);
    use std::io::Write;
    write!(cursor, "noise/{seq}").expect("26 bytes hold \"noise/\" and any u64");
    let len = cursor.position() as usize;
    let name = std::str::from_utf8(&name[..len]).expect("ASCII digits");
    let mut rng = Seeded::new(seed).rng(name);
    for v in out {
        *v = rng.next_normal() as f32;
    }
}

/// Per step k (τ_k = 1000·σ_k, k = 0..N−1) and per block: `modulation + t_mod(τ_k)`, computed once.
pub fn step_modulations<'a>(
    time: &TimeEmbedding,
    modulations: impl Iterator<Item = &'a [f32]> + Clone,
    sigmas: &[f64],
) -> Vec<Vec<Vec<f32>>> {
    sigmas[..sigmas.len() - 1]
        .iter()
        .map(|&s| {
            let t = time.t_mod(1000.0 * s);
            modulations
                .clone()
                .map(|m| m.iter().zip(&t).map(|(m, t)| m + t).collect())
                .collect()
        })
        .collect()
}

/// Per step k and per block: `modulation + t_mod(τ_k)` at the timesteps `taus`, computed once.
pub fn step_modulations_at<'a>(
    time: &TimeEmbedding,
    modulations: impl Iterator<Item = &'a [f32]> + Clone,
    taus: &[f64],
) -> Vec<Vec<Vec<f32>>> {
    taus.iter()
        .map(|&tau| {
            let t = time.t_mod(tau);
            modulations
                .clone()
                .map(|m| m.iter().zip(&t).map(|(m, t)| m + t).collect())
                .collect()
        })
        .collect()
}

/// One Euler step `x ← x + v·(σ_{k+1} − σ_k)`.
pub fn euler_step(x: &mut [f32], v: &[f32], sigma: f64, sigma_next: f64) {
    let dt = (sigma_next - sigma) as f32;
    for (x, v) in x.iter_mut().zip(v) {
        *x += v * dt;
    }
}

/// The sampler's timesteps `τ_k = 1000·σ_k` and Euler deltas `σ_{k+1} − σ_k`, k = 0..N−1; at
/// bf16 precision each rounded to bf16 (from their f32 values), as the authors' bf16 runtime
/// casts them to the latent's dtype (docs/design.md §13: 1000, 980, 952, 920, 884, 832, 768, 680, 556,
/// 358 for N = 10).
pub fn schedule(steps: usize, shift: f64, bf16: bool) -> (Vec<f64>, Vec<f32>) {
    let s = sigmas(steps, shift);
    let round = |x: f32| {
        if bf16 {
            kv_format::dtype::from_bf16(kv_format::dtype::to_bf16(x))
        } else {
            x
        }
    };
    let taus = s[..steps]
        .iter()
        .map(|&x| {
            if bf16 {
                f64::from(round((1000.0 * x) as f32))
            } else {
                1000.0 * x
            }
        })
        .collect();
    let deltas = (0..steps)
        .map(|k| {
            if bf16 {
                round(s[k + 1] as f32 - s[k] as f32)
            } else {
                (s[k + 1] - s[k]) as f32
            }
        })
        .collect();
    (taus, deltas)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_bf16_the_timesteps_are_the_authors() {
        let (taus, deltas) = schedule(10, 5.0, true);
        assert_eq!(
            taus,
            [1000.0, 980.0, 952.0, 920.0, 884.0, 832.0, 768.0, 680.0, 556.0, 358.0]
        );
        let s = sigmas(10, 5.0);
        for (k, d) in deltas.iter().enumerate() {
            let exact = (s[k + 1] - s[k]) as f32;
            assert_eq!(
                *d,
                kv_format::dtype::from_bf16(kv_format::dtype::to_bf16(exact)),
                "step {k}"
            );
        }
        let (taus, _) = schedule(10, 5.0, false);
        assert!((taus[1] - 978.26).abs() < 0.01, "{}", taus[1]);
    }

    #[test]
    fn the_ten_timesteps_of_the_design() {
        let want = [
            1000.0, 978.26, 952.38, 921.05, 882.35, 833.33, 769.23, 681.82, 555.56, 357.14,
        ];
        let s = sigmas(10, 5.0);
        assert_eq!(s.len(), 11);
        assert_eq!(s[10], 0.0);
        for (k, w) in want.iter().enumerate() {
            assert!(
                (1000.0 * s[k] - w).abs() < 0.005,
                "step {k}: {} vs {w}",
                1000.0 * s[k]
            );
        }
    }
}
