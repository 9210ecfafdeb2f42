//! The timing harness every suite of `wamctl bench` measures with: repeated and alternating
//! timings with their medians and percentiles ([`Timing`]), the machine's two ceilings measured in
//! the same run ([`Roofline`], [`RooflineProbe`]), a stage's row against them ([`Row`]) and the
//! weight bytes a stage streams, and the suites' outputs: the rows' table, their percentile plot
//! and the JSON results.
//!
//! Roofline (docs/design.md §9): a stage's FLOPs over the GFLOP/s of a large faer GEMM measured in the same
//! run, or the bytes it must stream over the read bandwidth measured in the same run, whichever
//! binds; the ratio is measured time / roofline time.

use anyhow::Result;
use kernels::faer::linalg::matmul::matmul;
use kernels::faer::{Accum, MatMut, MatRef};
use kernels::simd::HugePageBuf;
use models::Precision;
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

/// Runs `f(0)` .. `f(n - 1)` in rounds, `warmup` rounds and then `iters` rounds timed, each round
/// starting one variant later than the last: drift in the machine's state lands on all alike.
/// Returns each variant's timing and, for each, the median over the rounds of its time over
/// `f(0)`'s in the same round.
pub fn time_rounds(
    warmup: usize,
    iters: usize,
    n: usize,
    mut f: impl FnMut(usize),
) -> Vec<(Timing, f64)> {
    for _ in 0..warmup {
        (0..n).for_each(&mut f);
    }
    let mut ms = vec![Vec::new(); n];
    for round in 0..iters.max(1) {
        for i in 0..n {
            let which = (round + i) % n;
            let s = Instant::now();
            f(which);
            ms[which].push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    let first = ms[0].clone();
    ms.into_iter()
        .map(|t| {
            let mut ratios: Vec<f64> = t.iter().zip(&first).map(|(a, b)| a / b).collect();
            ratios.sort_by(f64::total_cmp);
            let ratio = ratios[ratios.len() / 2];
            (timing_of(t), ratio)
        })
        .collect()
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
    /// The int8 ceiling's W, as Q8_0 blocks (x is the bf16 ceiling's).
    int8_w: kernels::int8::PackedQ8,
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
            int8_w: kernels::int8::PackedQ8::quantize(
                &(0..n * n)
                    .map(|k| ((k % 13) as f32 - 6.0) * 0.01)
                    .collect::<Vec<_>>(),
                n,
                n,
            ),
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

    /// The same product on the table's int8 kernel, timed in ms: the int8 ceiling.
    fn int8_gemm_ms(&mut self) -> f64 {
        let par = kernels::par(self.threads);
        let n = self.n;
        let s = Instant::now();
        kernels::int8::matmul_q8(&self.bf16_x, n, n, &self.int8_w, None, &mut self.c, n, par);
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

    fn ceilings(&self, gemm_ms: f64, (bf16_ms, int8_ms): (f64, f64), read_ms: f64) -> Roofline {
        Roofline {
            gemm_gflops: self.gemm_flops() / (gemm_ms * 1e-3) / 1e9,
            bf16_gflops: self.gemm_flops() / (bf16_ms * 1e-3) / 1e9,
            int8_gflops: self.gemm_flops() / (int8_ms * 1e-3) / 1e9,
            read_gbps: (self.buf.len() * 4) as f64 / (read_ms * 1e-3) / 1e9,
        }
    }

    /// Both ceilings from one GEMM and one read, now.
    pub fn sample(&mut self) -> Roofline {
        let g = self.gemm_ms();
        let b = self.bf16_gemm_ms();
        let i = self.int8_gemm_ms();
        let r = self.read_ms();
        self.ceilings(g, (b, i), r)
    }

    /// Both ceilings from the medians of five GEMMs and five reads (one warm-up each), printed.
    pub fn measure(&mut self) -> Roofline {
        let gt = time(1, 5, || {
            self.gemm_ms();
        });
        let ht = time(1, 5, || {
            self.bf16_gemm_ms();
        });
        let it = time(1, 5, || {
            self.int8_gemm_ms();
        });
        let bt = time(1, 5, || {
            self.read_ms();
        });
        let roof = self.ceilings(gt.median_ms, (ht.median_ms, it.median_ms), bt.median_ms);
        println!(
            "roofline: f32 GEMM {n}^3 (faer) {:.1} GFLOP/s ({:.1} ms), bf16 product {n}^3 ({}) {:.1} GFLOP/s ({:.1} ms), int8 product {n}^3 ({}) {:.1} GFLOP/s ({:.1} ms), streaming read {:.1} GB/s ({:.1} ms), {} threads",
            roof.gemm_gflops,
            gt.median_ms,
            kernels::table::table().products_bf16,
            roof.bf16_gflops,
            ht.median_ms,
            kernels::table::table().products_int8,
            roof.int8_gflops,
            it.median_ms,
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
    /// int8: the int8 product kernel's own rate on the same product (x quantized included).
    pub int8_gflops: f64,
    pub read_gbps: f64,
}

impl Roofline {
    /// Both ceilings, measured now on `threads` threads (GEMM 2048³, medians of five).
    pub fn measure(threads: usize) -> Self {
        RooflineProbe::new(2048, threads).measure()
    }

    /// The time a stage of `flops` at `precision` that streams `bytes` takes at these ceilings,
    /// in ms, and which ceiling binds.
    pub(super) fn stage_ms(
        &self,
        flops: f64,
        bytes: f64,
        precision: Precision,
    ) -> (f64, &'static str) {
        let gflops = match precision {
            Precision::F32 => self.gemm_gflops,
            Precision::Bf16 => self.bf16_gflops,
            Precision::Int8 => self.int8_gflops,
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
pub(super) struct Row {
    pub(super) stage: String,
    pub(super) precision: Precision,
    pub(super) gflop: f64,
    /// Bytes the stage must stream from memory (weights and KV larger than the caches).
    pub(super) mbytes: f64,
    pub(super) timing: Timing,
    pub(super) gflops: f64,
    pub(super) roofline_ms: f64,
    pub(super) bound: &'static str,
    pub(super) ratio: f64,
}

pub(super) fn row(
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

pub(super) fn linear_bytes(l: &models::Linear) -> f64 {
    l.weight.bytes() as f64
}

pub(super) fn print_rows(rows: &[Row]) {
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
pub(super) fn write_plot(out: &Path, rows: &[Row], title: &str) -> Result<()> {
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

pub(super) fn write_json(out: &PathBuf, json: serde_json::Value) -> Result<()> {
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(out, serde_json::to_vec_pretty(&json)?)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// Weight bytes of a Wan block's matmuls (self q, k, v, o; cross q, o; FFN): the hub's blocks and
/// the MoT expert's.
pub(super) fn block_weight_bytes(b: &models::block::DitBlock) -> f64 {
    let cross = b.cross.iter().flat_map(|c| [&c.attn.q, &c.attn.o]);
    b.linears().into_iter().chain(cross).map(linear_bytes).sum()
}

/// `precision = "auto"` on one stage: what it resolves to on this host for the stage's weights
/// in f32, against the faster of the two fixed precisions measured in this run.
#[derive(Debug, serde::Serialize)]
pub(super) struct AutoCheck {
    stage: String,
    auto: Precision,
    why: String,
    faster: Precision,
    auto_ms: f64,
    faster_ms: f64,
    /// auto took the faster precision, or the one within 3 % of it (the run's noise).
    ok: bool,
}

/// [`AutoCheck`] for every stage with an f32 and a bf16 row, printed. `auto` resolves on the
/// weights of the process that runs the stage: `f32_weights(stage)`, else the stage's f32 row's
/// bytes (right where a stage streams its weights once, as the hub's do).
pub(super) fn auto_checks(
    rows: &[Row],
    f32_weights: impl Fn(&str) -> Option<u64>,
) -> Vec<AutoCheck> {
    let mut checks = Vec::new();
    for r in rows.iter().filter(|r| r.precision == Precision::F32) {
        let Some(bf16) = rows
            .iter()
            .find(|b| b.stage == r.stage && b.precision == Precision::Bf16)
        else {
            continue;
        };
        let (f32_ms, bf16_ms) = (r.timing.median_ms, bf16.timing.median_ms);
        let resolved = kernels::precision::resolve(
            wam_runtime::config::PrecisionKey::Auto,
            f32_weights(&r.stage).unwrap_or((r.mbytes * 1e6) as u64),
        );
        let (faster, faster_ms) = if bf16_ms < f32_ms {
            (Precision::Bf16, bf16_ms)
        } else {
            (Precision::F32, f32_ms)
        };
        let auto_ms = if resolved.precision == Precision::Bf16 {
            bf16_ms
        } else {
            f32_ms
        };
        let check = AutoCheck {
            stage: r.stage.clone(),
            auto: resolved.precision,
            why: resolved.describe,
            faster,
            auto_ms,
            faster_ms,
            ok: auto_ms <= faster_ms * 1.03,
        };
        println!(
            "auto: {}: {} ({:.2} ms), the faster fixed precision {} ({:.2} ms){}",
            check.stage,
            check.why,
            check.auto_ms,
            check.faster,
            check.faster_ms,
            if check.ok { "" } else { ": SLOWER" }
        );
        checks.push(check);
    }
    checks
}
