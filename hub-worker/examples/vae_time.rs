//! Times the VAE encoder on a 224x448 frame: `vae_time [DIM] [THREADS] [bf16|f32]` (seeded
//! weights).
use models::vae::VaeEncoder;
use std::time::Instant;
fn main() {
    let dim: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    let threads: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let cfg = models::vae::Config {
        dim,
        ..models::vae::Config::wan22()
    };
    let precision = match std::env::args().nth(3).as_deref() {
        Some("f32") => models::Precision::F32,
        _ => models::Precision::Bf16,
    };
    let mut seeded = checkpoint::Seeded::new(0);
    let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
    let mut vae = match VaeEncoder::load(&mut w, &cfg, (224, 448), false, threads) {
        Ok(v) => v,
        Err(e) => return eprintln!("{e}"),
    };
    let rgb: Vec<u8> = (0..224 * 448 * 3).map(|i| (i * 31 % 251) as u8).collect();
    let mut z = vec![0.0; 48 * 14 * 28];
    let n = if dim > 64 { 3 } else { 10 };
    for _ in 0..2 {
        let _ = vae.encode(&rgb, &mut z);
    }
    let t = Instant::now();
    for _ in 0..n {
        let _ = vae.encode(&rgb, &mut z);
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
    println!(
        "dim {dim}, {threads} threads: {ms:.2} ms, {:.3} GFLOP, {:.1} GFLOP/s",
        vae.flops() / 1e9,
        vae.flops() / ms / 1e6
    );
}
