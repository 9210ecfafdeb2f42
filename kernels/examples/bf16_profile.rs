//! One bf16 product shape on one kernel, repeated, for a profiler:
//! `perf record -- target/release/examples/bf16_profile 98 3072 3072 amx [reps] [threads]`.
use kernels::bf16::{matmul_bf16_on, PackedBf16};
use kernels::table::Bf16Variant;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let arg = |i: usize, d: usize| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (m, k, n) = (arg(1, 98), arg(2, 3072), arg(3, 3072));
    let v = match a.get(4).map(String::as_str) {
        Some("avx512bf16") => Bf16Variant::Avx512Bf16,
        Some("portable") => Bf16Variant::Portable,
        _ => Bf16Variant::Amx,
    };
    let reps = arg(5, 200);
    let threads = arg(6, 1);
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let par = kernels::par(threads);
    let x: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.01).sin()).collect();
    let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.013).cos()).collect();
    let bw = PackedBf16::from_f32(&w, n, k);
    let mut out = vec![0.0f32; m * n];
    let t = std::time::Instant::now();
    for _ in 0..reps {
        matmul_bf16_on(v, &x, k, m, &bw, None, &mut out, n, par);
    }
    let dt = t.elapsed().as_secs_f64() / reps as f64;
    println!(
        "{m}x{k}x{n} {v}: {:.3} ms, {:.0} GFLOP/s",
        dt * 1e3,
        2.0 * (m * k * n) as f64 / dt / 1e9
    );
}
