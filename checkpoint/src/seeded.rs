//! Weights without a file: the seeded-random init every model falls back to, a source that keeps
//! what it handed out (to save seeded weights), and the generator behind both.

use crate::weights::{Init, WeightError, WeightSource};

/// Seeded-random weights: every tensor from its own generator, seeded by (seed, tensor name), so a
/// tensor's values do not depend on which others were loaded before it.
#[derive(Debug, Clone)]
pub struct Seeded {
    pub seed: u64,
}

impl Seeded {
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// The generator of one tensor.
    pub fn rng(&self, name: &str) -> SplitMix64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        for b in name.bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        SplitMix64(h)
    }
}

impl WeightSource for Seeded {
    fn tensor(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Vec<f32>, WeightError> {
        let n: usize = shape.iter().product();
        let mut rng = self.rng(name);
        Ok(match init {
            Init::Const(c) => vec![c; n],
            Init::Uniform(b) => (0..n)
                .map(|_| (rng.next_f64() * 2.0 - 1.0) as f32 * b)
                .collect(),
            Init::Normal(s) => (0..n).map(|_| rng.next_normal() as f32 * s).collect(),
        })
    }

    fn contains(&self, _name: &str) -> bool {
        true
    }

    fn describe(&self) -> String {
        format!("seeded init (seed {})", self.seed)
    }
}

/// Wraps a source and keeps a copy of every tensor it hands out (to save seeded weights).
pub struct Capture<W: WeightSource> {
    pub inner: W,
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
}

impl<W: WeightSource> Capture<W> {
    pub fn new(inner: W) -> Self {
        Self {
            inner,
            tensors: Vec::new(),
        }
    }
}

impl<W: WeightSource> WeightSource for Capture<W> {
    fn tensor(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Vec<f32>, WeightError> {
        let t = self.inner.tensor(name, shape, init)?;
        self.tensors
            .push((name.to_string(), shape.to_vec(), t.clone()));
        Ok(t)
    }

    fn contains(&self, name: &str) -> bool {
        self.inner.contains(name)
    }

    fn describe(&self) -> String {
        self.inner.describe()
    }
}

/// SplitMix64: small, fast, and reproducible everywhere.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn next_normal(&mut self) -> f64 {
        let u1 = self.next_f64().max(f64::MIN_POSITIVE);
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}
