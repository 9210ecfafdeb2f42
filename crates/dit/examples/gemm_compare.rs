//! The two products behind the layers, side by side at the hub's and the action head's shapes:
//! faer's `matmul_xwt` (W `[out, in]` in place, column-major result + transpose) and the packed
//! AVX-512 `gemm::matmul_packed` that `Linear` uses. Median of 14 runs each, alternating:
//! `cargo run --release -p dit --example gemm_compare`.
use faer::Par;
use std::time::Instant;
fn main() {
    let threads = 2;
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let par = Par::rayon(threads);
    for (m, k, n) in [
        (98, 3072, 3072),
        (98, 3072, 14336),
        (98, 14336, 3072),
        (32, 1024, 4096),
        (32, 1024, 1024),
    ] {
        let x: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.01).sin()).collect();
        let mut w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.013).cos()).collect();
        if std::env::var("HUGE").is_ok() {
            let mut m = memmap2::MmapOptions::new()
                .len(n * k * 4 + (2 << 20))
                .map_anon()
                .unwrap();
            let off = (2usize << 20) - (m.as_ptr() as usize % (2 << 20));
            m.advise(memmap2::Advice::HugePage).unwrap();
            let s: &mut [f32] = unsafe {
                std::slice::from_raw_parts_mut(
                    m.as_mut_ptr().add(off % (2 << 20)) as *mut f32,
                    n * k,
                )
            };
            s.copy_from_slice(&w);
            let v = s.as_ptr();
            std::mem::forget(m);
            w = unsafe { Vec::from_raw_parts(v as *mut f32, n * k, n * k) };
        }
        let mut out = vec![0.0f32; m * n];
        let packed = dit::gemm::PackedWeight::pack(&w, n, k);
        let flops = 2.0 * (m * n * k) as f64;
        let mut t_a = Vec::new();
        let mut t_b = Vec::new();
        for it in 0..16 {
            let t = Instant::now();
            dit::linear::matmul_xwt(&x, m, &w, k, n, None, &mut out, par);
            if it >= 2 {
                t_a.push(t.elapsed().as_secs_f64());
            }
            let t = Instant::now();
            dit::gemm::matmul_packed(&x, m, &packed, None, &mut out, par);
            if it >= 2 {
                t_b.push(t.elapsed().as_secs_f64());
            }
        }
        t_a.sort_by(f64::total_cmp);
        t_b.sort_by(f64::total_cmp);
        let (a, b) = (t_a[t_a.len() / 2], t_b[t_b.len() / 2]);
        println!(
            "{m}x{k}x{n}: xwt {:.2} ms {:.0} GF/s | packed {:.2} ms {:.0} GF/s",
            a * 1e3,
            flops / a / 1e9,
            b * 1e3,
            flops / b / 1e9
        );
    }
}
