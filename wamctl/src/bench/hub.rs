//! `wamctl bench hub`: the demo-preset hub forward, one paper-width block (S_v = 98, prompt K/V
//! cached), and the VAE encoder on a 224×448 frame (Wan2.2's dim 160, and the demo preset's dim 8),
//! each in f32, bf16 and int8 against the roofline measured in the same run (each precision's
//! own product ceiling), and what `precision = "auto"` takes on each.

use super::harness::{
    auto_checks, block_weight_bytes, print_rows, row, time_rounds, write_json, write_plot, Roofline,
};
use anyhow::Result;
use models::wan::WanHub;
use models::Precision;
use shm_types::{KvBuffer, KvDtype};
use std::path::PathBuf;

/// The hub's stages on `threads` threads: their rows printed, plotted and written to `out`.
pub(super) fn run(threads: usize, out: &PathBuf) -> Result<()> {
    println!("bench hub");
    let roof = Roofline::measure(threads);
    let mut rows = Vec::new();
    // (stage, precision, median over the rounds of its time over f32's in the same round)
    let mut ratios: Vec<(&str, Precision, f64)> = Vec::new();

    const PRECISIONS: [Precision; 3] = [Precision::F32, Precision::Bf16, Precision::Int8];
    let latent: Vec<f32> = (0..48 * 14 * 28).map(|i| (i as f32 * 0.01).sin()).collect();
    // Every stage in each precision, side by side (docs/design.md §11), each against its own
    // ceiling; the precisions of a stage run in rounds, so drift lands on all alike.
    let demo = wam_runtime::config::preset_hub_model("demo").expect("built-in preset");
    let mut hubs = Vec::new();
    for precision in PRECISIONS {
        // The same seeded weights in every precision.
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let hub = WanHub::load(&mut w, &demo, [1, 14, 28], 128, threads)?;
        let prompt = hub.prepare_prompt([1; 32], vec![0.1; 128 * demo.text_dim])?;
        // The cache in the pipeline's default dtype (`pipeline.kv_dtype = "bf16"`).
        let kv = KvBuffer::zeros(KvDtype::Bf16, hub.layout().total_len());
        hubs.push((hub, prompt, kv));
    }
    let proprio = vec![0.1; demo.proprio_dim];
    // On rayon's pool, as the hub process runs it (`kernels::on_pool`).
    let timings = time_rounds(3, 30, PRECISIONS.len(), |i| {
        let (hub, prompt, kv) = &mut hubs[i];
        kernels::on_pool(|| hub.forward(&latent, &proprio, prompt, kv.values_mut()))
            .expect("shapes fixed above");
    });
    let label = "hub forward, demo preset (30 layers, dim 128, S_v 98)";
    for ((precision, (hub, ..)), (t, over_f32)) in PRECISIONS.iter().zip(&hubs).zip(timings) {
        let bytes = hub.blocks.iter().map(block_weight_bytes).sum::<f64>()
            + hub.layout().total_bytes(KvDtype::Bf16) as f64;
        rows.push(row((label, *precision), hub.flops(), bytes, t, roof));
        ratios.push((label, *precision, over_f32));
    }
    drop(hubs);

    let mut paper = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
    paper.num_layers = 1;
    let mut hubs = Vec::new();
    for precision in PRECISIONS {
        let mut seeded = checkpoint::Seeded::new(1);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut hub = WanHub::load(&mut w, &paper, [1, 14, 28], 128, threads)?;
        let mut prompt = hub.prepare_prompt([2; 32], vec![0.1; 128 * paper.text_dim])?;
        let mut kv = KvBuffer::zeros(KvDtype::Bf16, hub.layout().total_len());
        let proprio = vec![0.1; paper.proprio_dim];
        hub.forward(&latent, &proprio, &mut prompt, kv.values_mut())?;
        hubs.push((hub, prompt, kv));
    }
    let timings = time_rounds(2, 10, PRECISIONS.len(), |i| {
        let (hub, prompt, kv) = &mut hubs[i];
        kernels::on_pool(|| hub.run_full_block(0, prompt, kv.values_mut()));
    });
    let label = "one block, paper width (dim 3072, ffn 14336, S_v 98)";
    for ((precision, (hub, ..)), (t, over_f32)) in PRECISIONS.iter().zip(&hubs).zip(timings) {
        let bytes = block_weight_bytes(&hub.blocks[0]);
        rows.push(row((label, *precision), hub.block_flops(), bytes, t, roof));
        ratios.push((label, *precision, over_f32));
    }
    drop(hubs);

    // The VAE encoder (docs/design.md §5.6): Wan2.2's (dim 160) on a LIBERO frame, and the demo preset's.
    let mut vae_f32_bytes = std::collections::HashMap::new();
    let rgb: Vec<u8> = (0..224 * 448 * 3).map(|i| (i * 31 % 251) as u8).collect();
    for (label, cfg) in [
        (
            "VAE encoder, Wan2.2 (dim 160), 224x448 frame",
            models::vae::Config::wan22(),
        ),
        (
            "VAE encoder, demo preset (dim 8), 224x448 frame",
            models::vae::Config {
                dim: 8,
                ..models::vae::Config::wan22()
            },
        ),
    ] {
        vae_f32_bytes.insert(label, 4 * cfg.encoder_weight_count());
        let mut vaes = Vec::new();
        for precision in PRECISIONS {
            let mut seeded = checkpoint::Seeded::new(0);
            let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
            vaes.push(models::vae::VaeEncoder::load(
                &mut w,
                &cfg,
                (224, 448),
                false,
                threads,
            )?);
        }
        let (lh, lw) = vaes[0].latent_size();
        let mut z = vec![0.0; cfg.z_dim * lh * lw];
        let iters = if cfg.dim >= 64 { 3 } else { 20 };
        let timings = time_rounds(1, iters, PRECISIONS.len(), |i| {
            let vae = &mut vaes[i];
            kernels::on_pool(|| vae.encode(&rgb, &mut z)).expect("sizes fixed above");
        });
        for ((precision, vae), (t, over_f32)) in PRECISIONS.iter().zip(&vaes).zip(timings) {
            rows.push(row((label, *precision), vae.flops(), 0.0, t, roof));
            ratios.push((label, *precision, over_f32));
        }
    }
    print_rows(&rows);
    for (stage, precision, over_f32) in ratios.iter().filter(|r| r.1 != Precision::F32) {
        println!("{stage}: {precision} takes {over_f32:.2}x the f32 time (median of rounds)");
    }
    let auto = auto_checks(&rows, |stage| vae_f32_bytes.get(stage).copied());
    write_plot(out, &rows, "hub stages: time by percentile")?;
    write_json(
        out,
        serde_json::json!({"suite": "hub", "threads": threads, "roofline": roof, "rows": rows, "auto": auto,
            "over_f32": ratios.iter().map(|(s, p, r)| serde_json::json!({"stage": s, "precision": p, "over_f32": r})).collect::<Vec<_>>()}),
    )
}
