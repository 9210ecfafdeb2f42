//! The products of one paper-width Wan block (dim 3072, ffn 14336, 98 tokens) in f32 (packed
//! AVX-512) and in bf16 on every bf16 kernel this CPU runs, side by side: each product hot (the
//! same weight again), then the block's eight products in sequence over distinct weights (as a
//! frame meets them, 290 MB in bf16). Median of 9 runs each, alternating:
//! `cargo run --release -p kernels --example bf16_compare`.
use faer::Par;
use kernels::bf16::{matmul_bf16_on, PackedBf16};
use kernels::table::Bf16Variant;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let threads: usize = std::env::var("THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(2);
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let par = Par::rayon(threads);
    let variants: Vec<Bf16Variant> = Bf16Variant::available_all().collect();
    let shapes = [
        (98, 3072, 3072),
        (98, 3072, 14336),
        (98, 14336, 3072),
        (32, 1024, 3072),
        (32, 1024, 4096),
        (32, 4096, 1024),
    ];
    for (m, k, n) in shapes {
        let x: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.01).sin()).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.013).cos()).collect();
        let f32w = kernels::gemm::PackedWeight::pack(&w, n, k);
        let bw = PackedBf16::from_f32(&w, n, k);
        let mut out = vec![0.0f32; m * n];
        let flops = 2.0 * (m * n * k) as f64;
        let mut times = vec![Vec::new(); 1 + variants.len()];
        for _ in 0..9 {
            let t = Instant::now();
            kernels::gemm::matmul_packed(&x, m, &f32w, None, &mut out, par);
            times[0].push(t.elapsed().as_secs_f64());
            for (i, &v) in variants.iter().enumerate() {
                let t = Instant::now();
                matmul_bf16_on(v, &x, k, m, &bw, None, &mut out, n, par);
                times[1 + i].push(t.elapsed().as_secs_f64());
            }
        }
        let mut line = format!("{m}x{k}x{n} hot:");
        let f = median(times[0].clone());
        line += &format!(" f32 {:.2} ms ({:.0} GFLOP/s)", f * 1e3, flops / f / 1e9);
        for (i, v) in variants.iter().enumerate() {
            let t = median(times[1 + i].clone());
            line += &format!(" | {v} {:.2} ms ({:.0} GFLOP/s)", t * 1e3, flops / t / 1e9);
        }
        println!("{line}");
    }
    // One block's products over distinct weights, in the order a block runs them.
    let (s, d, f) = (98, 3072, 14336);
    let block: Vec<(usize, usize)> = [(d, d); 6].into_iter().chain([(d, f), (f, d)]).collect();
    let ws: Vec<(kernels::gemm::PackedWeight, PackedBf16)> = block
        .iter()
        .enumerate()
        .map(|(c, &(k, n))| {
            let w: Vec<f32> = (0..n * k).map(|i| ((i + c) as f32 * 0.013).cos()).collect();
            (
                kernels::gemm::PackedWeight::pack(&w, n, k),
                PackedBf16::from_f32(&w, n, k),
            )
        })
        .collect();
    let x: Vec<f32> = (0..s * f).map(|i| (i as f32 * 0.01).sin()).collect();
    let mut out = vec![0.0f32; s * f];
    let flops: f64 = block.iter().map(|&(k, n)| 2.0 * (s * k * n) as f64).sum();
    let bytes_bf16: f64 = block.iter().map(|&(k, n)| 2.0 * (k * n) as f64).sum();
    let mut times = vec![Vec::new(); 1 + variants.len()];
    for _ in 0..9 {
        let t = Instant::now();
        for (w, &(k, _)) in ws.iter().zip(&block) {
            kernels::gemm::matmul_packed(&x[..s * k], s, &w.0, None, &mut out, par);
        }
        times[0].push(t.elapsed().as_secs_f64());
        for (i, &v) in variants.iter().enumerate() {
            let t = Instant::now();
            for (w, &(k, n)) in ws.iter().zip(&block) {
                matmul_bf16_on(v, &x, k, s, &w.1, None, &mut out, n, par);
            }
            times[1 + i].push(t.elapsed().as_secs_f64());
        }
    }
    let mut line = format!(
        "block products ({:.1} GFLOP, {:.0} MB bf16):",
        flops / 1e9,
        bytes_bf16 / 1e6
    );
    let t = median(times[0].clone());
    line += &format!(" f32 {:.2} ms", t * 1e3);
    for (i, v) in variants.iter().enumerate() {
        let t = median(times[1 + i].clone());
        line += &format!(
            " | {v} {:.2} ms ({:.1} GB/s of weights)",
            t * 1e3,
            bytes_bf16 / t / 1e9
        );
    }
    println!("{line}");
}
