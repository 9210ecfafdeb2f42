//! `wamctl bench`: benchmarks reported as ratios to a baseline measured in the same run.
//!
//! Roofline (docs/design.md §9): a stage's FLOPs over the GFLOP/s of a large faer GEMM measured in the same
//! run, or the bytes it must stream over the read bandwidth measured in the same run, whichever
//! binds; the ratio is measured time / roofline time.
//!
//! `hub`: the demo-preset hub forward, one paper-width block (S_v = 98, prompt K/V cached), and the
//! VAE encoder on a 224×448 frame (Wan2.2's dim 160, and the demo preset's dim 8).
//! `head`: the action head at the paper shape: fast and literal docking, 10 denoising steps, the
//! MoT baseline on the same cache, and the hub's publish cost with 1 and 4 docked heads.
//! `kv`: the bf16 cache against the f32 cache side by side: the hub's publish at the paper shape
//! and the fast docking from each (docs/design.md §11, `pipeline.kv_dtype`).
//! `transport`: one KV hop over five transports at four sizes ([`transport`]).
//! `pipeline`: the demo pipeline end to end at 10 Hz for 60 s ([`pipeline`]).

pub mod link;
pub mod pipeline;
pub mod transport;

use anyhow::Result;
use kernels::faer::linalg::matmul::matmul;
use kernels::faer::{Accum, MatMut, MatRef};
use kernels::simd::HugePageBuf;
use models::wan::WanHub;
use models::Precision;
use shm_types::{KvBuffer, KvDtype};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Median and worst of repeated timings, in ms.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Timing {
    pub iters: usize,
    pub median_ms: f64,
    pub p99_ms: f64,
    pub min_ms: f64,
    /// Every timed iteration, sorted (for the plot).
    pub samples_ms: Vec<f64>,
}

/// Runs `f` `warmup` times, then `iters` times timed.
pub fn time(warmup: usize, iters: usize, mut f: impl FnMut()) -> Timing {
    for _ in 0..warmup {
        f();
    }
    let t: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    timing_of(t)
}

/// Runs `f(0)` and `f(1)` alternately, `warmup` times each and then `iters` times each timed:
/// drift in the machine's state lands on both alike. Returns both timings and the median over
/// the pairs of `f(1)`'s time over `f(0)`'s (each pair ran back to back).
pub fn time_alternating(
    warmup: usize,
    iters: usize,
    mut f: impl FnMut(usize),
) -> (Timing, Timing, f64) {
    for _ in 0..warmup {
        f(0);
        f(1);
    }
    let mut ms = [Vec::new(), Vec::new()];
    for i in 0..iters.max(1) {
        // Each variant goes first in every other pair.
        for which in [i % 2, 1 - i % 2] {
            let s = Instant::now();
            f(which);
            ms[which].push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mut ratios: Vec<f64> = ms[1].iter().zip(&ms[0]).map(|(b, a)| b / a).collect();
    ratios.sort_by(f64::total_cmp);
    let ratio = ratios[ratios.len() / 2];
    let [a, b] = ms.map(timing_of);
    (a, b, ratio)
}

/// The timing of `t` (milliseconds, any order).
fn timing_of(mut t: Vec<f64>) -> Timing {
    t.sort_by(f64::total_cmp);
    let q = |p: f64| t[((t.len() - 1) as f64 * p).round() as usize];
    Timing {
        iters: t.len(),
        median_ms: q(0.5),
        p99_ms: q(0.99),
        min_ms: t[0],
        samples_ms: t,
    }
}

/// The two ceilings' fixtures, allocated once: a square faer GEMM's operands and a streaming-read
/// buffer far larger than the caches. [`RooflineProbe::sample`] measures both once, so that a
/// benchmark can measure the ceilings beside each of its runs (the VM's speed drifts by up to 1.6x
/// within minutes: a ratio to a roofline measured minutes earlier carries that drift).
/// Both on transparent huge pages, as the weights and scratch the stages stream are
/// ([`kernels::simd::HugePageBuf`]: on this VM a streaming read runs ~1.6x faster on them), so that the
/// ceilings are the machine's best, not its 4 KiB-page figure.
pub struct RooflineProbe {
    /// Column-major `n × n` each.
    a: HugePageBuf,
    b: HugePageBuf,
    c: HugePageBuf,
    n: usize,
    buf: HugePageBuf,
    /// The bf16 ceiling's operands: W `n × n` packed for the table's bf16 kernel, x `n × n`.
    bf16_w: kernels::bf16::PackedBf16,
    bf16_x: Vec<f32>,
    threads: usize,
}

impl RooflineProbe {
    /// GEMM `n`³ and a 256 MB read, on `threads` threads.
    pub fn new(n: usize, threads: usize) -> Self {
        let read_len: usize = 64 << 20; // 256 MB of f32
        let filled = |len: usize, f: &dyn Fn(usize) -> f32| {
            let mut m = HugePageBuf::zeros(len);
            for (k, v) in m.iter_mut().enumerate() {
                *v = f(k);
            }
            m
        };
        Self {
            a: filled(n * n, &|k| ((k % n * 7 + k / n * 13) % 17) as f32 * 0.01),
            b: filled(n * n, &|k| ((k % n * 5 + k / n * 3) % 11) as f32 * 0.01),
            c: HugePageBuf::zeros(n * n),
            n,
            buf: filled(read_len, &|k| (k % 7) as f32),
            bf16_w: kernels::bf16::PackedBf16::from_f32(
                &(0..n * n)
                    .map(|k| ((k % 13) as f32 - 6.0) * 0.01)
                    .collect::<Vec<_>>(),
                n,
                n,
            ),
            bf16_x: (0..n * n).map(|k| ((k % 11) as f32 - 5.0) * 0.01).collect(),
            threads,
        }
    }

    /// One `n × n × n` product on the table's bf16 kernel (weights hot), timed in ms: the bf16
    /// ceiling of docs/design.md §11.
    fn bf16_gemm_ms(&mut self) -> f64 {
        let par = kernels::par(self.threads);
        let n = self.n;
        let s = Instant::now();
        kernels::bf16::matmul_bf16(&self.bf16_x, n, n, &self.bf16_w, None, &mut self.c, n, par);
        s.elapsed().as_secs_f64() * 1e3
    }

    fn gemm_flops(&self) -> f64 {
        2.0 * (self.n as f64).powi(3)
    }

    /// One GEMM, timed in ms.
    fn gemm_ms(&mut self) -> f64 {
        let par = kernels::par(self.threads);
        let s = Instant::now();
        let n = self.n;
        matmul(
            MatMut::from_column_major_slice_mut(&mut self.c, n, n),
            Accum::Replace,
            MatRef::from_column_major_slice(&self.a, n, n),
            MatRef::from_column_major_slice(&self.b, n, n),
            1.0f32,
            par,
        );
        kernels::simd::clear_upper_state();
        s.elapsed().as_secs_f64() * 1e3
    }

    /// One read of the whole buffer by `threads` threads at once (each its own part), in ms.
    /// One thread alone pulls about half of what two do on this machine (10 against 20 GB/s).
    fn read_ms(&self) -> f64 {
        let part = self.buf.len().div_ceil(self.threads.max(1));
        let s = Instant::now();
        let mut sink = 0.0f32;
        std::thread::scope(|scope| {
            let sums: Vec<_> = self
                .buf
                .chunks(part)
                .map(|c| scope.spawn(move || stream_sum(c)))
                .collect();
            for s in sums {
                sink += s.join().unwrap_or(0.0);
            }
        });
        std::hint::black_box(sink);
        s.elapsed().as_secs_f64() * 1e3
    }

    fn ceilings(&self, gemm_ms: f64, bf16_ms: f64, read_ms: f64) -> Roofline {
        Roofline {
            gemm_gflops: self.gemm_flops() / (gemm_ms * 1e-3) / 1e9,
            bf16_gflops: self.gemm_flops() / (bf16_ms * 1e-3) / 1e9,
            read_gbps: (self.buf.len() * 4) as f64 / (read_ms * 1e-3) / 1e9,
        }
    }

    /// Both ceilings from one GEMM and one read, now.
    pub fn sample(&mut self) -> Roofline {
        let g = self.gemm_ms();
        let b = self.bf16_gemm_ms();
        let r = self.read_ms();
        self.ceilings(g, b, r)
    }

    /// Both ceilings from the medians of five GEMMs and five reads (one warm-up each), printed.
    pub fn measure(&mut self) -> Roofline {
        let gt = time(1, 5, || {
            self.gemm_ms();
        });
        let ht = time(1, 5, || {
            self.bf16_gemm_ms();
        });
        let bt = time(1, 5, || {
            self.read_ms();
        });
        let roof = self.ceilings(gt.median_ms, ht.median_ms, bt.median_ms);
        println!(
            "roofline: f32 GEMM {n}^3 (faer) {:.1} GFLOP/s ({:.1} ms), bf16 product {n}^3 ({}) {:.1} GFLOP/s ({:.1} ms), streaming read {:.1} GB/s ({:.1} ms), {} threads",
            roof.gemm_gflops,
            gt.median_ms,
            kernels::table::table().products_bf16,
            roof.bf16_gflops,
            ht.median_ms,
            roof.read_gbps,
            bt.median_ms,
            self.threads,
            n = self.n,
        );
        roof
    }
}

/// Sum of `buf` with sixteen independent partial sums: the loop vectorizes and is limited by
/// memory, not by add latency.
fn stream_sum(buf: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    for c in buf.chunks_exact(16) {
        for i in 0..16 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum()
}

/// The machine's two ceilings, measured in this run.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Roofline {
    /// f32: a large faer GEMM.
    pub gemm_gflops: f64,
    /// bf16: the bf16 product kernel's own rate on a large product (docs/design.md §11).
    pub bf16_gflops: f64,
    pub read_gbps: f64,
}

impl Roofline {
    /// Both ceilings, measured now on `threads` threads (GEMM 2048³, medians of five).
    pub fn measure(threads: usize) -> Self {
        RooflineProbe::new(2048, threads).measure()
    }

    /// The time a stage of `flops` at `precision` that streams `bytes` takes at these ceilings,
    /// in ms, and which ceiling binds.
    fn stage_ms(&self, flops: f64, bytes: f64, precision: Precision) -> (f64, &'static str) {
        let gflops = match precision {
            Precision::F32 => self.gemm_gflops,
            Precision::Bf16 => self.bf16_gflops,
        };
        let compute_ms = flops / (gflops * 1e9) * 1e3;
        let memory_ms = bytes / (self.read_gbps * 1e9) * 1e3;
        if memory_ms > compute_ms {
            (memory_ms, "memory")
        } else {
            (compute_ms, "compute")
        }
    }
}

#[derive(Debug, serde::Serialize)]
struct Row {
    stage: String,
    precision: Precision,
    gflop: f64,
    /// Bytes the stage must stream from memory (weights and KV larger than the caches).
    mbytes: f64,
    timing: Timing,
    gflops: f64,
    roofline_ms: f64,
    bound: &'static str,
    ratio: f64,
}

fn row(
    (stage, precision): (&str, Precision),
    flops: f64,
    bytes: f64,
    timing: Timing,
    roof: Roofline,
) -> Row {
    let (roofline_ms, bound) = roof.stage_ms(flops, bytes, precision);
    Row {
        stage: stage.into(),
        precision,
        gflop: flops / 1e9,
        mbytes: bytes / 1e6,
        gflops: flops / (timing.median_ms * 1e-3) / 1e9,
        roofline_ms,
        bound,
        ratio: timing.median_ms / roofline_ms,
        timing,
    }
}

fn linear_bytes(l: &models::Linear) -> f64 {
    l.weight.bytes() as f64
}

fn print_rows(rows: &[Row]) {
    println!(
        "{:<55} {:>5} {:>8} {:>8} {:>10} {:>9} {:>8} {:>12} {:>8} {:>6}",
        "stage",
        "prec",
        "GFLOP",
        "MB",
        "median ms",
        "p99 ms",
        "GFLOP/s",
        "roofline ms",
        "bound",
        "ratio"
    );
    for r in rows {
        println!(
            "{:<55} {:>5} {:>8.3} {:>8.1} {:>10.2} {:>9.2} {:>8.1} {:>12.2} {:>8} {:>6.2}",
            r.stage,
            r.precision.to_string(),
            r.gflop,
            r.mbytes,
            r.timing.median_ms,
            r.timing.p99_ms,
            r.gflops,
            r.roofline_ms,
            r.bound,
            r.ratio
        );
    }
}

/// The suite's percentile plot beside its JSON (`<out>.svg`): one line per stage.
fn write_plot(out: &Path, rows: &[Row], title: &str) -> Result<()> {
    let series: Vec<(String, hdrhistogram::Histogram<u64>)> = rows
        .iter()
        .map(|r| {
            let mut h = wam_runtime::hops::new_histogram();
            for &ms in &r.timing.samples_ms {
                let _ = h.record(((ms * 1e6) as u64).max(1));
            }
            (r.stage.clone(), h)
        })
        .collect();
    let path = out.with_extension("svg");
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&path, wam_runtime::report::percentile_svg(&series, title))?;
    println!("plot: {}", path.display());
    Ok(())
}

fn write_json(out: &PathBuf, json: serde_json::Value) -> Result<()> {
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(out, serde_json::to_vec_pretty(&json)?)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// Weight bytes of a Wan block's matmuls (self q, k, v, o; cross q, o; FFN): the hub's blocks and
/// the MoT expert's.
fn block_weight_bytes(b: &models::block::DitBlock) -> f64 {
    let cross = b.cross.iter().flat_map(|c| [&c.attn.q, &c.attn.o]);
    b.linears().into_iter().chain(cross).map(linear_bytes).sum()
}

fn hub(threads: usize, out: &PathBuf) -> Result<()> {
    println!("bench hub");
    let roof = Roofline::measure(threads);
    let mut rows = Vec::new();

    // Every stage in both precisions, side by side (docs/design.md §11), each against its own ceiling.
    for precision in [Precision::F32, Precision::Bf16] {
        let demo = wam_runtime::config::preset_hub_model("demo").expect("built-in preset");
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut hub = WanHub::load(&mut w, &demo, [1, 14, 28], 128, threads)?;
        let mut prompt = hub.prepare_prompt([1; 32], vec![0.1; 128 * demo.text_dim])?;
        // The cache in the pipeline's default dtype (`pipeline.kv_dtype = "bf16"`).
        let mut kv = KvBuffer::zeros(KvDtype::Bf16, hub.layout().total_len());
        let latent: Vec<f32> = (0..48 * 14 * 28).map(|i| (i as f32 * 0.01).sin()).collect();
        let proprio = vec![0.1; demo.proprio_dim];
        // On rayon's pool, as the hub process runs it (`kernels::on_pool`).
        let t = time(3, 30, || {
            kernels::on_pool(|| hub.forward(&latent, &proprio, &mut prompt, kv.values_mut()))
                .expect("shapes fixed above")
        });
        let bytes = hub.blocks.iter().map(block_weight_bytes).sum::<f64>()
            + hub.layout().total_bytes(KvDtype::Bf16) as f64;
        rows.push(row(
            (
                "hub forward, demo preset (30 layers, dim 128, S_v 98)",
                precision,
            ),
            hub.flops(),
            bytes,
            t,
            roof,
        ));
        drop(hub);

        let mut paper = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
        paper.num_layers = 1;
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut hub = WanHub::load(&mut w, &paper, [1, 14, 28], 128, threads)?;
        let mut prompt = hub.prepare_prompt([2; 32], vec![0.1; 128 * paper.text_dim])?;
        let mut kv = KvBuffer::zeros(KvDtype::Bf16, hub.layout().total_len());
        let proprio = vec![0.1; paper.proprio_dim];
        hub.forward(&latent, &proprio, &mut prompt, kv.values_mut())?;
        let t = time(2, 10, || {
            kernels::on_pool(|| hub.run_full_block(0, &prompt, kv.values_mut()))
        });
        let bytes = block_weight_bytes(&hub.blocks[0]);
        rows.push(row(
            (
                "one block, paper width (dim 3072, ffn 14336, S_v 98)",
                precision,
            ),
            hub.block_flops(),
            bytes,
            t,
            roof,
        ));
    }
    // The VAE encoder (docs/design.md §5.6): Wan2.2's (dim 160) on a LIBERO frame, and the demo preset's.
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
        for precision in [Precision::F32, Precision::Bf16] {
            let mut seeded = checkpoint::Seeded::new(0);
            let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
            let mut vae = models::vae::VaeEncoder::load(&mut w, &cfg, (224, 448), false, threads)?;
            let rgb: Vec<u8> = (0..224 * 448 * 3).map(|i| (i * 31 % 251) as u8).collect();
            let (lh, lw) = vae.latent_size();
            let mut z = vec![0.0; cfg.z_dim * lh * lw];
            let iters = if cfg.dim >= 64 { 3 } else { 20 };
            let t = time(1, iters, || {
                kernels::on_pool(|| vae.encode(&rgb, &mut z)).expect("sizes fixed above")
            });
            rows.push(row((label, precision), vae.flops(), 0.0, t, roof));
        }
    }
    print_rows(&rows);
    write_plot(out, &rows, "hub stages: time by percentile")?;
    write_json(
        out,
        serde_json::json!({"suite": "hub", "threads": threads, "roofline": roof, "rows": rows}),
    )
}

/// The stages `bench/peer_torch.py` times in PyTorch, ours, in both precisions: the paper-width
/// block (prompt K/V cached) and the whole action head (fast docking + 10 steps) on the paper
/// cache. One JSON line of medians in ms, for the peer script to read.
fn peer_stages(threads: usize) -> Result<()> {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    let mut res = serde_json::Map::new();
    let case = head_worker::paper::PaperCase::new();
    let released_cfg: ActionConfig = case.head_table("action").try_into()?;
    // The paper's full KV-Fusion docking (docs/design.md §5.2), and the released Faster-WAM's readout
    // (the preset's, docs/design.md §13).
    let cfg = ActionConfig {
        readout: Some(models::fusion::lite::Readout::KvFusion),
        ..released_cfg.clone()
    };
    let (kv, view) = (case.kv, case.view(KvDtype::Bf16));
    for precision in [Precision::F32, Precision::Bf16] {
        let mut paper = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
        paper.num_layers = 1;
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut hub = WanHub::load(&mut w, &paper, [1, 14, 28], 128, threads)?;
        let mut prompt = hub.prepare_prompt([2; 32], vec![0.1; 128 * paper.text_dim])?;
        let mut kvbuf = KvBuffer::zeros(KvDtype::Bf16, hub.layout().total_len());
        let latent: Vec<f32> = (0..48 * 14 * 28).map(|i| (i as f32 * 0.01).sin()).collect();
        let proprio = vec![0.1; paper.proprio_dim];
        hub.forward(&latent, &proprio, &mut prompt, kvbuf.values_mut())?;
        let t = time(2, 7, || {
            kernels::on_pool(|| hub.run_full_block(0, &prompt, kvbuf.values_mut()))
        });
        res.insert(format!("block {precision}"), t.median_ms.into());
        drop(hub);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), kv, threads)?;
        let noise = vec![0.1; cfg.horizon * cfg.action_dim];
        let mut actions = vec![0.0; cfg.horizon * cfg.action_dim];
        let t = time(2, 7, || head.run(&view, &noise, &mut actions));
        res.insert(format!("action head {precision}"), t.median_ms.into());
        drop(head);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut released = ActionHead::load(&mut w, released_cfg.clone(), kv, threads)?;
        let t = time(2, 7, || released.run(&view, &noise, &mut actions));
        res.insert(format!("released head {precision}"), t.median_ms.into());
    }
    println!("{}", serde_json::Value::Object(res));
    Ok(())
}

/// The full KV-Fusion dock of a head built with `readout = "kv_fusion"`.
fn full_dock(d: &mut models::fusion::lite::ActionDock) -> &mut models::fusion::full::Dock {
    d.full()
        .expect("the benchmark builds its head with readout = \"kv_fusion\"")
}

/// The action head at the paper shape: L_v = 30, S_v = 98, D'_v = 3072; head dim 1024, ffn 4096,
/// 24 x 128, 10 steps.
fn head(threads: usize, out: &PathBuf) -> Result<()> {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    println!("bench head");
    let mut probe = RooflineProbe::new(2048, threads);
    let roof = probe.measure();
    let case = head_worker::paper::PaperCase::new();
    let cfg: ActionConfig = case.head_table("action").try_into()?;
    // The paper's full KV-Fusion docking (docs/design.md §5.2), whose stages these rows time.
    let cfg = ActionConfig {
        readout: Some(models::fusion::lite::Readout::KvFusion),
        ..cfg
    };
    // The released Faster-WAM head (docs/design.md §13): the preset's own readout, Lite KV-Fusion.
    let released_cfg: ActionConfig = case.head_table("action").try_into()?;
    let mot_cfg: head_worker::heads::mot::MotConfig = case.head_table("mot").try_into()?;
    // The pipeline's default cache (bf16), and the same values in f32 for the side-by-side rows.
    let (kv, view, view_f32) = (case.kv, case.view(KvDtype::Bf16), case.view(KvDtype::F32));
    let layout = kv.layout();
    let mut rows = Vec::new();
    let mut summary = serde_json::Map::new();
    let mut summary_cache = serde_json::Map::new();
    let noise = vec![0.1; cfg.horizon * cfg.action_dim];
    let mut actions = vec![0.0; cfg.horizon * cfg.action_dim];
    // Bytes: the fast path reads every layer's K and V once, writes and re-reads the mixed
    // matrices, and reads W_k, W_v once; the literal path reads the cache and W_k, W_v per layer.
    let kv_bytes = layout.kv_len() as f64 * 2.0;
    // Every stage in both precisions, side by side (docs/design.md §11), each against its own ceiling.
    for precision in [Precision::F32, Precision::Bf16] {
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), kv, threads)?;
        let n = head.dock.fused_len();
        let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
        let dock_w = full_dock(&mut head.dock).weight_bytes() as f64;
        let mixed = full_dock(&mut head.dock).mixed_bytes() as f64;
        // From an f32 cache and from a bf16 cache, alternating (docs/design.md §11: `kv_dtype`).
        let views = [&view_f32, &view];
        let (fast_f32, fast, bf16_over_f32) =
            time_alternating(2, 10, |i| head.dock.fuse(views[i], &mut fk, &mut fv));
        println!(
            "{precision}: the fast docking from a bf16 cache takes {bf16_over_f32:.2}x its time from an f32 cache (median of paired runs)"
        );
        summary_cache.insert(precision.to_string(), bf16_over_f32.into());
        rows.push(row(
            ("docking, fast path, from an f32 cache", precision),
            full_dock(&mut head.dock).flops_fast(),
            2.0 * kv_bytes + 2.0 * mixed + dock_w,
            fast_f32,
            roof,
        ));
        let fast_row = row(
            ("docking, fast path (layer mix first)", precision),
            full_dock(&mut head.dock).flops_fast(),
            kv_bytes + 2.0 * mixed + dock_w,
            fast.clone(),
            roof,
        );
        let literal = time(1, 3, || {
            full_dock(&mut head.dock).fuse_literal(&view, &mut fk, &mut fv)
        });
        let lv = layout.num_layers as f64;
        rows.push(fast_row);
        rows.push(row(
            ("docking, literal path (channel mix every layer)", precision),
            full_dock(&mut head.dock).flops_literal(),
            kv_bytes + lv * dock_w,
            literal.clone(),
            roof,
        ));
        head.dock.fuse(&view, &mut fk, &mut fv);
        head.fused_k.copy_from_slice(&fk);
        head.fused_v.copy_from_slice(&fv);
        let step_bytes = step_bytes(&head);
        let steps = cfg.steps as f64;
        let denoise = time(2, 10, || head.sample(&noise, &mut actions));
        let denoise_row = row(
            ("denoising, 10 steps (horizon 32)", precision),
            head.flops_denoise(),
            steps * step_bytes,
            denoise,
            roof,
        );
        let whole = time(2, 10, || head.run(&view, &noise, &mut actions));
        let flops = full_dock(&mut head.dock).flops_fast() + head.flops_denoise();
        let mut w = row(
            ("whole head (fast docking + 10 steps)", precision),
            flops,
            kv_bytes + 2.0 * mixed + dock_w + steps * step_bytes,
            whole.clone(),
            roof,
        );
        // Its roofline is the sum of its stages' rooflines: each stage binds on its own ceiling.
        let fast_row = &rows[rows.len() - 2];
        w.roofline_ms = fast_row.roofline_ms + denoise_row.roofline_ms;
        w.bound = "stages";
        w.ratio = whole.median_ms / w.roofline_ms;
        let paired = paired_whole_head(&mut probe, fast_row, &denoise_row, || {
            head.run(&view, &noise, &mut actions)
        });
        println!("{precision}: {}", paired.summary());
        rows.push(denoise_row);
        rows.push(w);
        drop(head);
        // The MoT baseline on the same cache: 30 blocks, 10 steps, hub keys as they are.
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut mot = head_worker::heads::mot::MotHead::load(&mut w, mot_cfg.clone(), kv, threads)
            .map_err(anyhow::Error::msg)?;
        let mot_bytes =
            mot_cfg.steps as f64 * mot.blocks.iter().map(block_weight_bytes).sum::<f64>();
        let mot_t = time(1, 3, || mot.run(&view, &noise, &mut actions));
        let mot_flops = mot.flops();
        rows.push(row(
            ("MoT baseline head (30 blocks, 10 steps)", precision),
            mot_flops,
            mot_bytes,
            mot_t.clone(),
            roof,
        ));
        let lite = released_rows(
            (&released_cfg, precision, threads),
            &case,
            (&views, kv_bytes),
            &fast,
            roof,
            &mut rows,
        )?;
        let speedup = literal.median_ms / fast.median_ms;
        let dot_vs_mot = mot_t.median_ms / whole.median_ms;
        let flop_ratio = mot_flops / flops;
        println!("{precision}: fast docking is {speedup:.1}x faster than literal");
        println!(
            "{precision}: the DoT action head is {dot_vs_mot:.1}x faster than the MoT baseline on the same cache (FLOP ratio {flop_ratio:.1}x)"
        );
        summary.insert(
            precision.to_string(),
            serde_json::json!({"whole_paired": paired, "docking_speedup": speedup, "dot_vs_mot": dot_vs_mot, "flop_ratio": flop_ratio, "released": lite}),
        );
    }
    print_rows(&rows);
    write_plot(out, &rows, "action head and MoT stages: time by percentile")?;
    let fan = transport::fan_out()?;
    println!(
        "hub publish of the paper cache (bf16; loan, store every layer, send, notify): {}",
        fan.summary()
    );
    let publish = transport::publish_by_dtype()?;
    println!("{}", publish.summary());
    write_json(
        out,
        serde_json::json!({"suite": "head", "threads": threads, "roofline": roof, "rows": rows,
            "precisions": summary, "docking_bf16_over_f32_cache": summary_cache,
            "fan_out": fan, "publish_by_dtype": publish}),
    )
}

/// Bytes one denoising step of `head` streams: every block weight once (they exceed the
/// caches), plus the fused cache.
fn step_bytes(head: &head_worker::heads::action::ActionHead) -> f64 {
    head.blocks
        .iter()
        .map(|b| b.linears().into_iter().map(linear_bytes).sum::<f64>())
        .sum::<f64>()
        + ((head.fused_k.len() + head.fused_v.len()) * 4) as f64
}

/// The released Faster-WAM head's rows (docs/design.md §13: Lite KV-Fusion, 10 steps) at `precision`,
/// beside the full KV-Fusion's just measured (`full`: its docking from the bf16 cache): the Lite
/// docking from an f32 and from a bf16 cache, alternating, against reading the cache once at
/// the measured bandwidth, and the whole head. Returns the ratios the targets name.
fn released_rows(
    (cfg, precision, threads): (&head_worker::heads::action::ActionConfig, Precision, usize),
    case: &head_worker::paper::PaperCase,
    (views, kv_bytes): (&[&shm_types::KvCacheView<'_>; 2], f64),
    full: &Timing,
    roof: Roofline,
    rows: &mut Vec<Row>,
) -> Result<serde_json::Value> {
    use head_worker::heads::action::ActionHead;
    let mut seeded = checkpoint::Seeded::new(0);
    let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
    let mut head = ActionHead::load(&mut w, cfg.clone(), case.kv, threads)?;
    let n = head.dock.fused_len();
    let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
    let (from_f32, from_bf16, bf16_over_f32) =
        time_alternating(3, 20, |i| head.dock.fuse(views[i], &mut fk, &mut fv));
    // The mix reads the cache once and writes the fused K and V.
    let written = (2 * n * 4) as f64;
    let flops = head.dock.flops();
    rows.push(row(
        ("Lite KV-Fusion docking, from an f32 cache", precision),
        flops,
        2.0 * kv_bytes + written,
        from_f32.clone(),
        roof,
    ));
    rows.push(row(
        ("Lite KV-Fusion docking (released Faster-WAM)", precision),
        flops,
        kv_bytes + written,
        from_bf16.clone(),
        roof,
    ));
    let read_once_ms = kv_bytes / (roof.read_gbps * 1e9) * 1e3;
    let over_full = from_bf16.median_ms / full.median_ms;
    let over_read = from_bf16.median_ms / read_once_ms;
    println!(
        "{precision}: Lite KV-Fusion docking {:.2} ms from the bf16 cache ({:.2} ms from f32, {bf16_over_f32:.2}x): {over_full:.3}x the full KV-Fusion docking (target <= 0.1x), {over_read:.2}x reading the bf16 cache once at {:.1} GB/s ({read_once_ms:.2} ms; target <= 1.5x)",
        from_bf16.median_ms, from_f32.median_ms, roof.read_gbps
    );
    let step_bytes = step_bytes(&head);
    let noise = vec![0.1; cfg.horizon * cfg.action_dim];
    let mut actions = vec![0.0; cfg.horizon * cfg.action_dim];
    let whole = time(2, 10, || head.run(views[1], &noise, &mut actions));
    rows.push(row(
        ("whole released head (Lite docking + 10 steps)", precision),
        flops + head.flops_denoise(),
        kv_bytes + written + cfg.steps as f64 * step_bytes,
        whole.clone(),
        roof,
    ));
    Ok(serde_json::json!({
        "lite_bf16_cache_ms": from_bf16.median_ms, "lite_f32_cache_ms": from_f32.median_ms,
        "lite_bf16_over_f32": bf16_over_f32, "lite_over_full_docking": over_full,
        "lite_over_reading_the_cache_once": over_read, "whole_released_head_ms": whole.median_ms,
    }))
}

/// The whole head against a roofline measured beside each run: [`PAIRS`] runs, each between two
/// samples of both ceilings (one GEMM, one read), its roofline from the higher sample of each
/// ceiling around it (the machine at its best then: the ratio errs on the high side).
#[derive(Debug, serde::Serialize)]
struct PairedRatio {
    /// Sorted.
    ratios: Vec<f64>,
    median: f64,
    /// Runs within the 1.5x target.
    within_target: usize,
    /// The ceilings measured around the runs: lowest and highest GEMM GFLOP/s and read GB/s.
    gemm_gflops: (f64, f64),
    read_gbps: (f64, f64),
}

const PAIRS: usize = 10;
const HEAD_TARGET: f64 = 1.5;

impl PairedRatio {
    fn summary(&self) -> String {
        format!(
            "whole head against the roofline measured around each of {} runs: median {:.2}x (range {:.2} to {:.2}), within {HEAD_TARGET}x in {} of {}; GEMM {:.0}-{:.0} GFLOP/s, read {:.1}-{:.1} GB/s around the runs",
            self.ratios.len(),
            self.median,
            self.ratios[0],
            self.ratios[self.ratios.len() - 1],
            self.within_target,
            self.ratios.len(),
            self.gemm_gflops.0,
            self.gemm_gflops.1,
            self.read_gbps.0,
            self.read_gbps.1,
        )
    }
}

/// `run` (the whole head) timed [`PAIRS`] times, each against the stages' rooflines (docking and
/// denoising: their FLOPs and bytes as in their rows) at the better of the ceilings measured just
/// before and just after it.
fn paired_whole_head(
    probe: &mut RooflineProbe,
    docking: &Row,
    denoising: &Row,
    mut run: impl FnMut(),
) -> PairedRatio {
    let whole_ms = |roof: &Roofline| {
        let stage = |r: &Row| roof.stage_ms(r.gflop * 1e9, r.mbytes * 1e6, r.precision).0;
        stage(docking) + stage(denoising)
    };
    let mut before = probe.sample();
    let mut ceilings = vec![before];
    let mut ratios = Vec::with_capacity(PAIRS);
    for _ in 0..PAIRS {
        let s = Instant::now();
        run();
        let ms = s.elapsed().as_secs_f64() * 1e3;
        let after = probe.sample();
        // The faster of the two samples of each ceiling: the machine at its best around the
        // run, so the ratio errs on the high side.
        let best = Roofline {
            gemm_gflops: before.gemm_gflops.max(after.gemm_gflops),
            bf16_gflops: before.bf16_gflops.max(after.bf16_gflops),
            read_gbps: before.read_gbps.max(after.read_gbps),
        };
        ratios.push(ms / whole_ms(&best));
        ceilings.push(after);
        before = after;
    }
    ratios.sort_by(f64::total_cmp);
    let range = |f: fn(&Roofline) -> f64| {
        let v = ceilings.iter().map(f);
        (
            v.clone().fold(f64::INFINITY, f64::min),
            v.fold(0.0, f64::max),
        )
    };
    PairedRatio {
        median: ratios[PAIRS / 2],
        within_target: ratios.iter().filter(|&&r| r <= HEAD_TARGET).count(),
        gemm_gflops: range(|r| r.gemm_gflops),
        read_gbps: range(|r| r.read_gbps),
        ratios,
    }
}

/// The bf16 cache against the f32 cache, each pair of runs back to back: the hub's publish at the
/// paper shape ([`transport::publish_by_dtype`]) and the action head's fast docking from the
/// paper cache in each dtype, at both precisions.
fn kv(threads: usize, out: &PathBuf) -> Result<()> {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    println!("bench kv: the bf16 KV cache against the f32 one, side by side");
    let publish = transport::publish_by_dtype()?;
    println!("{}", publish.summary());
    let case = head_worker::paper::PaperCase::new();
    let cfg: ActionConfig = case.head_table("action").try_into()?;
    // The paper's full KV-Fusion docking (docs/design.md §5.2), whose stages these rows time.
    let cfg = ActionConfig {
        readout: Some(models::fusion::lite::Readout::KvFusion),
        ..cfg
    };
    let views = KvDtype::ALL.map(|d| case.view(d));
    let mut docking = serde_json::Map::new();
    for precision in [Precision::F32, Precision::Bf16] {
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), case.kv, threads)?;
        let n = head.dock.fused_len();
        let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
        let (from_f32, from_bf16, ratio) =
            time_alternating(3, 20, |i| head.dock.fuse(&views[i], &mut fk, &mut fv));
        println!(
            "{precision} weights: the fast docking from the f32 cache median {:.1} ms, from the bf16 cache {:.1} ms: {ratio:.2}x over the run pairs (target <= 0.6x)",
            from_f32.median_ms, from_bf16.median_ms
        );
        // Its first step alone, the only one that reads the cache.
        let (mix_f32, mix_bf16, mix_ratio) =
            time_alternating(3, 20, |i| full_dock(&mut head.dock).mix(&views[i]));
        println!(
            "{precision} weights: of it the layer mix (the one step that reads the cache) from the f32 cache {:.1} ms, from the bf16 cache {:.1} ms: {mix_ratio:.2}x",
            mix_f32.median_ms, mix_bf16.median_ms
        );
        docking.insert(
            precision.to_string(),
            serde_json::json!({"f32_cache_ms": from_f32.median_ms, "bf16_cache_ms": from_bf16.median_ms, "bf16_over_f32": ratio,
                "mix_f32_cache_ms": mix_f32.median_ms, "mix_bf16_cache_ms": mix_bf16.median_ms, "mix_bf16_over_f32": mix_ratio}),
        );
    }
    write_json(
        out,
        serde_json::json!({"suite": "kv", "threads": threads, "publish": publish, "docking": docking}),
    )
}

/// The hub's publish cost with 1 and with 4 docked readers, measured in several rounds (each
/// its own pair of set-ups, messages alternating between them): whether the fan-out target holds
/// run after run on this machine, not just once.
fn fanout(out: &PathBuf) -> Result<()> {
    const ROUNDS: usize = 5;
    println!(
        "bench fanout: {ROUNDS} rounds of 100 message pairs of the paper cache in bf16 (36.1 MB), 1 vs 4 readers and the A/A control 1 vs 1"
    );
    let (mut rounds, mut controls) = (Vec::new(), Vec::new());
    for r in 0..ROUNDS {
        let f = transport::fan_out()?;
        println!("round {}: {}", r + 1, f.summary());
        let c = transport::fan_out_control()?;
        println!("round {} control: {}", r + 1, c.summary());
        rounds.push(f);
        controls.push(c);
    }
    let sorted = |v: &[transport::FanOut], f: fn(&transport::FanOut) -> f64| {
        let mut v: Vec<f64> = v.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let changes = sorted(&rounds, |f| f.change_pct);
    let of_medians = sorted(&rounds, |f| f.change_of_medians_pct);
    let control = sorted(&controls, |f| f.change_pct);
    let within = changes.iter().filter(|c| c.abs() <= 5.0).count();
    let last = ROUNDS - 1;
    println!(
        "change with 4 readers over the message pairs: median {:+.1} %, range {:+.1} to {:+.1} %, within 5 % in {within} of {ROUNDS} rounds (between the medians: {:+.1} to {:+.1} %); the A/A control (1 vs 1 reader, measured the same way): median {:+.1} %, range {:+.1} to {:+.1} %",
        changes[ROUNDS / 2],
        changes[0],
        changes[last],
        of_medians[0],
        of_medians[last],
        control[ROUNDS / 2],
        control[0],
        control[last],
    );
    write_json(
        out,
        serde_json::json!({"suite": "fanout", "rounds": rounds, "controls": controls, "median_change_pct": changes[ROUNDS / 2], "median_control_pct": control[ROUNDS / 2], "within_5pct": within}),
    )
}

/// What `wamctl bench` was asked for.
/// The benchmark suites.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Suite {
    /// The Wan2.2 hub against the GEMM roofline.
    Hub,
    /// The action head (full KV-Fusion and the released Lite head) and the MoT baseline.
    Head,
    /// One KV hop over five transports and four sizes.
    Transport,
    /// The demo pipeline end to end (`--config`, `--seconds`).
    Pipeline,
    /// The paper-shape cache across two hosts on loopback.
    Link,
    /// The hub's publish with 1 against 4 docked readers.
    Fanout,
    /// The bf16 KV cache against the f32 one: publish and docking.
    Kv,
    /// One JSON line of our stages for `bench/peer_torch.py`.
    Peer,
}

impl Suite {
    fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self)
            .map(|v| v.get_name().to_string())
            .unwrap_or_default()
    }
}

/// `wamctl bench`: benchmarks as ratios to a baseline measured in the same run; each suite
/// prints a table and writes JSON (and a plot beside it).
#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(value_enum, default_value = "hub")]
    pub suite: Suite,
    /// JSON results (default: runs/bench/<suite>.json).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `pipeline`: the pipeline to run.
    #[arg(long, default_value = "configs/demo.toml")]
    pub config: PathBuf,
    /// `pipeline`: how long to run it.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
}

pub fn run(args: BenchArgs) -> Result<i32> {
    let BenchArgs {
        suite,
        out,
        config,
        seconds,
    } = args;
    let kernels = kernels::table::init()?;
    println!("kernels: {}", kernels.describe());
    let threads = wam_runtime::process::available_cores().len().max(1);
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/bench/{}.json", suite.name())));
    match suite {
        Suite::Hub => hub(threads, &out)?,
        Suite::Head => head(threads, &out)?,
        Suite::Transport => transport::run(&out)?,
        Suite::Pipeline => pipeline::run(&config, seconds, &out)?,
        Suite::Link => link::run(&out)?,
        Suite::Fanout => fanout(&out)?,
        Suite::Kv => kv(threads, &out)?,
        Suite::Peer => peer_stages(threads)?,
    }
    Ok(0)
}
