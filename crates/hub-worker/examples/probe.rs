use hub_worker::wan::WanHub;
use std::time::Instant;
fn main() {
    let m = wam_runtime::config::preset_hub_model("demo").unwrap();
    let mut hub = WanHub::load(&mut dit::Seeded::new(0), &m, [1, 14, 28], 128, 1).unwrap();
    let mut p = hub.prepare_prompt([0; 32], vec![0.1; 128 * 128]).unwrap();
    let mut kv = vec![0.0; hub.layout().total_len()];
    let latent = vec![0.3; 48 * 14 * 28];
    let pr = vec![0.1; 8];
    for _ in 0..30 {
        let t = Instant::now();
        hub.forward(&latent, &pr, &mut p, &mut kv).unwrap();
        println!(
            "{:.1} ms ({:.2} GFLOP)",
            t.elapsed().as_secs_f64() * 1e3,
            hub.flops() / 1e9
        );
    }
    let l = hub.layout();
    for i in [0, 5, 15, 29] {
        let v = &kv[l.section(i, shm_types::KvPart::V)];
        let m = v.iter().fold(0.0f32, |a, b| a.max(b.abs()));
        println!("layer {i}: max |V| = {m}");
    }
    let t = std::time::Instant::now();
    let mut s = 0.0f32;
    for i in 0..2_580_000 {
        s += (-(i as f32) * 1e-4).exp();
    }
    println!(
        "2.58M expf: {:.1} ms ({s})",
        t.elapsed().as_secs_f64() * 1e3
    );
}
#[allow(dead_code)]
fn stats() {}
