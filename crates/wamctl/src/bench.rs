//! `wamctl bench`: benchmarks reported as ratios to a baseline measured in the same run.
//!
//! `hub`: the demo-preset hub forward and one paper-width block (S_v = 98, prompt K/V cached),
//! each beside its FLOP count and the GFLOP/s of a large faer GEMM measured in the same run (the
//! roofline); the ratio is measured time / (FLOPs / GEMM GFLOP/s).

use anyhow::{bail, Result};
use dit::faer::linalg::matmul::matmul;
use dit::faer::{Accum, Mat};
use hub_worker::wan::WanHub;
use std::path::PathBuf;
use std::time::Instant;

/// Median and worst of repeated timings, in ms.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Timing {
    pub iters: usize,
    pub median_ms: f64,
    pub p99_ms: f64,
    pub min_ms: f64,
}

/// Runs `f` `warmup` times, then `iters` times timed.
pub fn time(warmup: usize, iters: usize, mut f: impl FnMut()) -> Timing {
    for _ in 0..warmup {
        f();
    }
    let mut t: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    let q = |p: f64| t[((t.len() - 1) as f64 * p).round() as usize];
    Timing {
        iters: t.len(),
        median_ms: q(0.5),
        p99_ms: q(0.99),
        min_ms: t[0],
    }
}

/// GFLOP/s of a large square faer GEMM on `threads` threads (the roofline of this run).
pub fn gemm_gflops(n: usize, threads: usize) -> (f64, Timing) {
    let a = Mat::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 13) % 17) as f32 * 0.01);
    let b = Mat::<f32>::from_fn(n, n, |i, j| ((i * 5 + j * 3) % 11) as f32 * 0.01);
    let mut c = Mat::<f32>::zeros(n, n);
    let par = dit::par(threads);
    let t = time(1, 5, || {
        matmul(
            c.as_mut(),
            Accum::Replace,
            a.as_ref(),
            b.as_ref(),
            1.0f32,
            par,
        );
        dit::simd::clear_upper_state();
    });
    (2.0 * (n as f64).powi(3) / (t.median_ms * 1e-3) / 1e9, t)
}

#[derive(Debug, serde::Serialize)]
struct Row {
    stage: String,
    gflop: f64,
    timing: Timing,
    gflops: f64,
    roofline_ms: f64,
    ratio: f64,
}

fn row(stage: &str, flops: f64, timing: Timing, gemm: f64) -> Row {
    let roofline_ms = flops / (gemm * 1e9) * 1e3;
    Row {
        stage: stage.into(),
        gflop: flops / 1e9,
        gflops: flops / (timing.median_ms * 1e-3) / 1e9,
        roofline_ms,
        ratio: timing.median_ms / roofline_ms,
        timing,
    }
}

fn hub(threads: usize, out: &PathBuf) -> Result<()> {
    println!("bench hub: {threads} threads; roofline = a 2048^3 faer GEMM measured in this run");
    let (gemm, gt) = gemm_gflops(2048, threads);
    println!(
        "GEMM 2048^3: {gemm:.1} GFLOP/s (median of {} runs, {:.1} ms)",
        gt.iters, gt.median_ms
    );
    let mut rows = Vec::new();

    let demo = wam_runtime::config::preset_hub_model("demo").expect("built-in preset");
    let mut hub = WanHub::load(&mut dit::Seeded::new(0), &demo, [1, 14, 28], 128, threads)?;
    let mut prompt = hub.prepare_prompt([1; 32], vec![0.1; 128 * demo.text_dim])?;
    let mut kv = vec![0.0; hub.layout().total_len()];
    let latent: Vec<f32> = (0..48 * 14 * 28).map(|i| (i as f32 * 0.01).sin()).collect();
    let proprio = vec![0.1; demo.proprio_dim];
    let t = time(3, 30, || {
        hub.forward(&latent, &proprio, &mut prompt, &mut kv)
            .expect("shapes fixed above")
    });
    rows.push(row(
        "hub forward, demo preset (30 layers, dim 128, S_v 98)",
        hub.flops(),
        t,
        gemm,
    ));
    drop(hub);

    let mut paper = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
    paper.num_layers = 1;
    let mut hub = WanHub::load(&mut dit::Seeded::new(0), &paper, [1, 14, 28], 128, threads)?;
    let mut prompt = hub.prepare_prompt([2; 32], vec![0.1; 128 * paper.text_dim])?;
    let mut kv = vec![0.0; hub.layout().total_len()];
    let proprio = vec![0.1; paper.proprio_dim];
    hub.forward(&latent, &proprio, &mut prompt, &mut kv)?;
    let t = time(2, 10, || hub.run_full_block(0, &prompt, &mut kv));
    rows.push(row(
        "one block, paper width (dim 3072, ffn 14336, S_v 98)",
        hub.block_flops(),
        t,
        gemm,
    ));

    println!(
        "{:<56} {:>9} {:>10} {:>10} {:>9} {:>12} {:>7}",
        "stage", "GFLOP", "median ms", "p99 ms", "GFLOP/s", "roofline ms", "ratio"
    );
    for r in &rows {
        println!(
            "{:<56} {:>9.3} {:>10.2} {:>10.2} {:>9.1} {:>12.2} {:>7.2}",
            r.stage, r.gflop, r.timing.median_ms, r.timing.p99_ms, r.gflops, r.roofline_ms, r.ratio
        );
    }
    let json =
        serde_json::json!({"suite": "hub", "threads": threads, "gemm_gflops": gemm, "rows": rows});
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(out, serde_json::to_vec_pretty(&json)?)?;
    println!("wrote {}", out.display());
    Ok(())
}

fn print_rows(rows: &[Row]) {
    println!(
        "{:<56} {:>9} {:>10} {:>10} {:>9} {:>12} {:>7}",
        "stage", "GFLOP", "median ms", "p99 ms", "GFLOP/s", "roofline ms", "ratio"
    );
    for r in rows {
        println!(
            "{:<56} {:>9.3} {:>10.2} {:>10.2} {:>9.1} {:>12.2} {:>7.2}",
            r.stage, r.gflop, r.timing.median_ms, r.timing.p99_ms, r.gflops, r.roofline_ms, r.ratio
        );
    }
}

/// The action head at the paper shape: L_v = 30, S_v = 98, D'_v = 3072; head dim 1024, ffn 4096,
/// 24 x 128, 10 steps.
fn head(threads: usize, out: &PathBuf) -> Result<()> {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    use shm_types::{KvCacheView, KvHeader};
    println!("bench head: {threads} threads; roofline = a 2048^3 faer GEMM measured in this run");
    let (gemm, gt) = gemm_gflops(2048, threads);
    println!(
        "GEMM 2048^3: {gemm:.1} GFLOP/s (median of {} runs, {:.1} ms)",
        gt.iters, gt.median_ms
    );
    let paper_preset = wam_runtime::config::PRESETS
        .iter()
        .find(|(n, _)| *n == "paper")
        .expect("built-in preset")
        .1;
    let table: toml::Table = paper_preset.parse()?;
    let cfg: ActionConfig = table["heads"]["action"].clone().try_into()?;
    let model = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
    let kv = shm_types::KvShape {
        num_layers: model.num_layers as u32,
        grid: [1, 7, 14],
        num_heads: model.num_heads as u32,
        head_dim: model.head_dim as u32,
        rope_split: shm_types::rope3d_split(model.head_dim as u32)?,
        rope_theta: model.rope_theta,
        context_rows: 129,
        text_dim: model.text_dim as u32,
    };
    let layout = kv.layout();
    let mut rng = dit::Seeded::new(1).rng("kv");
    let payload: Vec<f32> = (0..layout.total_len())
        .map(|_| rng.next_normal() as f32 * 0.5)
        .collect();
    let mut header = KvHeader::default();
    kv.write_header(&mut header);
    let view = KvCacheView::new(&header, layout, &payload).expect("layout-sized payload");
    let mut head = ActionHead::load(&mut dit::Seeded::new(0), cfg.clone(), kv, threads)?;
    let n = head.dock.fused_len();
    let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
    let mut rows = Vec::new();
    let fast = time(2, 10, || head.dock.fuse(&view, &mut fk, &mut fv));
    rows.push(row(
        "docking, fast path (layer mix first)",
        head.dock.flops_fast(),
        fast,
        gemm,
    ));
    let literal = time(1, 3, || head.dock.fuse_literal(&view, &mut fk, &mut fv));
    rows.push(row(
        "docking, literal path (channel mix every layer)",
        head.dock.flops_literal(),
        literal,
        gemm,
    ));
    let noise = vec![0.1; cfg.horizon * cfg.action_dim];
    let mut actions = vec![0.0; cfg.horizon * cfg.action_dim];
    head.dock.fuse(&view, &mut fk, &mut fv);
    head.fused_k.copy_from_slice(&fk);
    head.fused_v.copy_from_slice(&fv);
    let denoise = time(2, 10, || head.sample(&noise, &mut actions));
    rows.push(row(
        "denoising, 10 steps (horizon 32)",
        head.flops_denoise(),
        denoise,
        gemm,
    ));
    let whole = time(2, 10, || head.run(&view, &noise, &mut actions));
    rows.push(row(
        "whole head (fast docking + 10 steps)",
        head.dock.flops_fast() + head.flops_denoise(),
        whole,
        gemm,
    ));
    print_rows(&rows);
    println!(
        "fast docking is {:.1}x faster than literal",
        literal.median_ms / fast.median_ms
    );
    let json = serde_json::json!({"suite": "head", "threads": threads, "gemm_gflops": gemm, "rows": rows,
        "docking_speedup": literal.median_ms / fast.median_ms});
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(out, serde_json::to_vec_pretty(&json)?)?;
    println!("wrote {}", out.display());
    Ok(())
}

pub fn run(suite: Option<String>, out: Option<PathBuf>) -> Result<i32> {
    let threads = wam_runtime::process::available_cores().len().max(1);
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let suite = suite.unwrap_or_else(|| "hub".into());
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/bench/{suite}.json")));
    match suite.as_str() {
        "hub" => hub(threads, &out)?,
        "head" => head(threads, &out)?,
        "transport" | "pipeline" => {
            bail!("`wamctl bench {suite}` is not built yet; `wamctl bench hub` and `wamctl bench head` are")
        }
        other => bail!("unknown benchmark suite {other:?}; suites: hub, transport, head, pipeline"),
    }
    Ok(0)
}
