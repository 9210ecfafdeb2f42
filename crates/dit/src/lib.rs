//! Math shared by the hub and the docked heads (DESIGN §4).
//!
//! - [`linear`]: `Linear(x) = x·Wᵀ + b` into preallocated outputs;
//! - [`gemm`]: the packed-weight AVX-512 product behind [`Linear`] (skinny: rows = tokens);
//! - [`norm`]: LayerNorm (with and without affine) and full-width RMSNorm;
//! - [`act`]: GELU (tanh) and SiLU;
//! - [`embed`]: the sinusoidal timestep embedding;
//! - [`rope`]: interleaved RoPE, 1D and 3D, and its undo;
//! - [`attention`]: multi-head attention, parallel over heads, with a stable softmax;
//! - [`weights`]: the safetensors weight store (memory-mapped; F32, BF16, F16 → f32; sharded) and
//!   the seeded default init used when there is no weights file.

pub mod act;
pub mod attention;
pub mod embed;
pub mod gemm;
pub mod linear;
pub mod modules;
pub mod norm;
pub mod rope;
pub mod simd;
pub mod weights;

pub use faer;
pub use faer::Par;
pub use linear::Linear;
pub use weights::{Init, SafetensorsFile, Seeded, WeightError, WeightSource};

/// The faer parallelism for `threads` threads (`Par::Seq` for one).
pub fn par(threads: usize) -> Par {
    if threads <= 1 {
        Par::Seq
    } else {
        Par::rayon(threads)
    }
}
