//! The two products behind the layers, side by side at the hub's and the action head's shapes:
//! faer's `matmul_xwt` (W `[out, in]` in place, column-major result + transpose) and the packed
//! AVX-512 `gemm::matmul_packed` that `Linear` uses. Median of 14 runs each, alternating:
//! `cargo run --release -p kernels --example gemm_compare`.
use faer::Par;
use std::time::Instant;

fn main() {
    let threads: usize = std::env::var("THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(2);
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let par = Par::rayon(threads);
    for (m, k, n) in [
        (98, 3072, 3072),
        (98, 3072, 14336),
        (98, 14336, 3072),
        (32, 1024, 3072),
        (32, 3072, 1024),
        (32, 1024, 4096),
        (32, 4096, 1024),
    ] {
        let x: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.01).sin()).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.013).cos()).collect();
        let packed = kernels::gemm::PackedWeight::pack(&w, n, k);
        let mut out = vec![0.0f32; m * n];
        let flops = 2.0 * (m * n * k) as f64;
        let (a, b) = alternating_medians(
            16,
            &mut out,
            |out| kernels::product::matmul_xwt(&x, m, &w, k, n, None, out, par),
            |out| kernels::gemm::matmul_packed(&x, m, &packed, None, out, par),
        );
        println!(
            "{m}x{k}x{n}: faer {:.2} ms {:.0} GFLOP/s | packed {:.2} ms {:.0} GFLOP/s",
            a * 1e3,
            flops / a / 1e9,
            b * 1e3,
            flops / b / 1e9
        );
    }
    // Cold weights: one product over each of several distinct weights (more bytes than the
    // caches hold), as a denoising step or a block meets them.
    for (m, k, n, copies) in [
        (32, 1024, 4096, 16),
        (32, 4096, 1024, 16),
        (98, 3072, 3072, 8),
    ] {
        let x: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.01).sin()).collect();
        let ws: Vec<_> = (0..copies)
            .map(|c| {
                let w: Vec<f32> = (0..n * k).map(|i| ((i + c) as f32 * 0.013).cos()).collect();
                kernels::gemm::PackedWeight::pack(&w, n, k)
            })
            .collect();
        let mut out = vec![0.0f32; m * n];
        let mut t_all = Vec::new();
        for it in 0..8 {
            let t = Instant::now();
            for w in &ws {
                kernels::gemm::matmul_packed(&x, m, w, None, &mut out, par);
            }
            if it >= 1 {
                t_all.push(t.elapsed().as_secs_f64() / copies as f64);
            }
        }
        t_all.sort_by(f64::total_cmp);
        let t = t_all[t_all.len() / 2];
        let flops = 2.0 * (m * n * k) as f64;
        println!(
            "cold {m}x{k}x{n} ({} MB of weights): packed {:.2} ms {:.0} GFLOP/s, {:.1} GB/s of weights",
            (copies * n * k * 4) >> 20,
            t * 1e3,
            flops / t / 1e9,
            (n * k * 4) as f64 / t / 1e9
        );
    }
    // The docking's per-head projection: [98 x 3072] x [3072 x 128] on one thread (the heads
    // are what is spread over the threads), faer against the packed kernel reading x in place at
    // the dock's padded stride.
    let (m, k, n, stride) = (98, 3072, 128, 3088);
    let x: Vec<f32> = (0..m * stride).map(|i| (i as f32 * 0.01).sin()).collect();
    let xc: Vec<f32> = (0..m)
        .flat_map(|r| x[r * stride..r * stride + k].to_vec())
        .collect();
    let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.013).cos()).collect();
    let packed = kernels::gemm::PackedWeight::pack(&w, n, k);
    let mut out = vec![0.0f32; m * n];
    let (a, b) = alternating_medians(
        30,
        &mut out,
        |out| kernels::product::matmul_xwt(&xc, m, &w, k, n, None, out, Par::Seq),
        |out| kernels::gemm::matmul_packed_rows(&x, stride, m, &packed, None, out, n, Par::Seq),
    );
    let flops = 2.0 * (m * n * k) as f64;
    println!(
        "dock projection {m}x{k}x{n}, one thread: faer {:.0} GFLOP/s | packed, x in place at stride {stride}, {:.0} GFLOP/s",
        flops / a / 1e9,
        flops / b / 1e9
    );
}

/// Median seconds of `faer` and of `packed` over `iters` alternating runs (the first two of each
/// are warm-up).
fn alternating_medians(
    iters: usize,
    out: &mut [f32],
    faer: impl Fn(&mut [f32]),
    packed: impl Fn(&mut [f32]),
) -> (f64, f64) {
    let (mut faer_t, mut packed_t) = (Vec::new(), Vec::new());
    for it in 0..iters {
        for (f, times) in [
            (&faer as &dyn Fn(&mut [f32]), &mut faer_t),
            (&packed, &mut packed_t),
        ] {
            let t = Instant::now();
            f(out);
            if it >= 2 {
                times.push(t.elapsed().as_secs_f64());
            }
        }
    }
    faer_t.sort_by(f64::total_cmp);
    packed_t.sort_by(f64::total_cmp);
    (faer_t[faer_t.len() / 2], packed_t[packed_t.len() / 2])
}
