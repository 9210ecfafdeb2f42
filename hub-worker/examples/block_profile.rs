//! One paper-width Wan block (dim 3072, ffn 14336, 98 tokens, prompt K/V cached) repeated, at a
//! precision, for a profiler:
//! `perf record -- target/release/examples/block_profile bf16 20`.
use models::wan::WanHub;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let precision = match args.get(1).map(String::as_str) {
        Some("f32") => models::Precision::F32,
        _ => models::Precision::Bf16,
    };
    let reps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20);
    let threads = 2;
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let mut paper = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
    paper.num_layers = 1;
    let mut seeded = checkpoint::Seeded::new(0);
    let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
    let mut hub = WanHub::load(&mut w, &paper, [1, 14, 28], 128, threads)?;
    let mut prompt = hub.prepare_prompt([2; 32], vec![0.1; 128 * paper.text_dim])?;
    let mut kv = vec![0.0; hub.layout().total_len()];
    let latent: Vec<f32> = (0..48 * 14 * 28).map(|i| (i as f32 * 0.01).sin()).collect();
    hub.forward(
        &latent,
        &[0.1; 8],
        &mut prompt,
        shm_types::KvValuesMut::F32(&mut kv),
    )?;
    let mut t = Vec::new();
    for _ in 0..reps {
        let s = std::time::Instant::now();
        kernels::on_pool(|| hub.run_full_block(0, &prompt, shm_types::KvValuesMut::F32(&mut kv)));
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    println!(
        "{precision} block: median {:.2} ms, min {:.2} ms",
        t[t.len() / 2],
        t[0]
    );
    Ok(())
}
