//! The docking's layer mix alone at the paper shape (24 rows, 30 layers, 3072 channels, 98
//! tokens of K) on one thread: from one token's rows kept hot, and from a whole cache, for bf16
//! and f32 coefficients over a bf16 cache and f32 coefficients over an f32 one.
//! `cargo run --release -p kernels --example mix_time`
use kernels::mix::{mix_rows, MixOut, MixWeights};
use kv_format::dtype::{from_bf16, to_bf16, KvValues};
use std::time::Instant;

fn main() {
    let (rows, layers, dv, s) = (24usize, 30usize, 3072usize, 98usize);
    let a: Vec<u16> = (0..rows * layers)
        .map(|i| to_bf16((i as f32 * 0.1).sin()))
        .collect();
    let w_bf16 = MixWeights::bf16(&a, rows, layers);
    let w_f32 = MixWeights::f32(w_bf16.values().to_vec(), rows, layers);
    // The cache's layout: layer-major, K and V of a layer 2·S_v·D'_v apart.
    let section = s * dv;
    let x: Vec<u16> = (0..layers * 2 * section)
        .map(|i| to_bf16((i as f32 * 0.001).cos()))
        .collect();
    let x_f32: Vec<f32> = x.iter().map(|&b| from_bf16(b)).collect();
    let stride = rows * dv + 32;
    let mut out = kernels::simd::HugePageBuf::<u16>::zeros(s * stride);
    let cases: [(&str, &MixWeights, bool); 3] = [
        ("bf16 cache, bf16 A", &w_bf16, true),
        ("bf16 cache, f32 A", &w_f32, true),
        ("f32 cache, f32 A", &w_f32, false),
    ];
    for (name, hot) in [("hot (token 0 again)", true), ("from the cache", false)] {
        for (what, w, bf16) in cases {
            let mut times = Vec::new();
            for _ in 0..15 {
                let t0 = Instant::now();
                for t in 0..s {
                    let at = if hot { 0 } else { t * dv };
                    let xv = if bf16 {
                        KvValues::Bf16(&x[at..])
                    } else {
                        KvValues::F32(&x_f32[at..])
                    };
                    let o = MixOut::Bf16(&mut out[t * stride..(t + 1) * stride]);
                    mix_rows(w, xv, 2 * section, dv, None, o, dv, true);
                }
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(f64::total_cmp);
            let macs = (rows * layers * dv * s) as f64;
            let ms = times[times.len() / 2];
            println!("{name}, {what}: {ms:.2} ms, {:.1} GMAC/s", macs / ms / 1e6);
        }
    }
}
