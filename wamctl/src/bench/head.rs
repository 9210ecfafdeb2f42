//! `wamctl bench head`: the action head at the paper shape: fast and literal docking, 10 denoising
//! steps, the whole head (also against a roofline measured around each run), the MoT baseline on the
//! same cache and the released Faster-WAM head (Lite KV-Fusion), in f32, bf16 and int8, and what `auto` takes on each; then the hub's
//! publish cost with 1 and 4 docked heads and in each cache dtype ([`super::publish`]).

use super::harness::{
    auto_checks, block_weight_bytes, linear_bytes, print_rows, row, time, time_alternating,
    write_json, write_plot, Roofline, RooflineProbe, Row, Timing,
};
use super::publish;
use anyhow::Result;
use models::Precision;
use shm_types::KvDtype;
use std::path::PathBuf;
use std::time::Instant;

/// The full KV-Fusion dock of a head built with `readout = "kv_fusion"`.
pub(super) fn full_dock(
    d: &mut models::fusion::lite::ActionDock,
) -> &mut models::fusion::full::Dock {
    d.full()
        .expect("the benchmark builds its head with readout = \"kv_fusion\"")
}

/// The action head at the paper shape: L_v = 30, S_v = 98, D'_v = 3072; head dim 1024, ffn 4096,
/// 24 x 128, 10 steps.
pub(super) fn run(threads: usize, out: &PathBuf) -> Result<()> {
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
    // Each stage's process's weights in f32 (what `auto` resolves on), from the f32 rounds.
    let mut f32_weights = std::collections::HashMap::new();
    let mut note_weights = |rows: &[Row], precision: Precision, bytes: f64| {
        if precision == Precision::F32 {
            for r in rows {
                f32_weights.insert(r.stage.clone(), bytes as u64);
            }
        }
    };
    for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
        let first_row = rows.len();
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
        note_weights(&rows[first_row..], precision, blocks_bytes(&head) + dock_w);
        drop(head);
        // The MoT baseline on the same cache: 30 blocks, 10 steps, hub keys as they are.
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut mot = head_worker::heads::mot::MotHead::load(&mut w, mot_cfg.clone(), kv, threads)
            .map_err(anyhow::Error::msg)?;
        let mot_weights = mot.blocks.iter().map(block_weight_bytes).sum::<f64>();
        let mot_bytes = mot_cfg.steps as f64 * mot_weights;
        let mot_t = time(1, 3, || mot.run(&view, &noise, &mut actions));
        let mot_flops = mot.flops();
        rows.push(row(
            ("MoT baseline head (30 blocks, 10 steps)", precision),
            mot_flops,
            mot_bytes,
            mot_t.clone(),
            roof,
        ));
        note_weights(&rows[rows.len() - 1..], precision, mot_weights);
        let first_row = rows.len();
        let (lite, released_weights) = released_rows(
            (&released_cfg, precision, threads),
            &case,
            (&views, kv_bytes),
            &fast,
            roof,
            &mut rows,
        )?;
        note_weights(&rows[first_row..], precision, released_weights);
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
    let auto = auto_checks(&rows, |stage| f32_weights.get(stage).copied());
    write_plot(out, &rows, "action head and MoT stages: time by percentile")?;
    let fan = publish::fan_out()?;
    println!(
        "hub publish of the paper cache (bf16; loan, store every layer, send, notify): {}",
        fan.summary()
    );
    let publish = publish::publish_by_dtype()?;
    println!("{}", publish.summary());
    write_json(
        out,
        serde_json::json!({"suite": "head", "threads": threads, "roofline": roof, "rows": rows,
            "precisions": summary, "docking_bf16_over_f32_cache": summary_cache,
            "fan_out": fan, "publish_by_dtype": publish, "auto": auto}),
    )
}

/// Bytes one denoising step of `head` streams: every block weight once (they exceed the
/// caches), plus the fused cache.
fn step_bytes(head: &head_worker::heads::action::ActionHead) -> f64 {
    blocks_bytes(head) + ((head.fused_k.len() + head.fused_v.len()) * 4) as f64
}

/// Bytes of `head`'s blocks' weights.
fn blocks_bytes(head: &head_worker::heads::action::ActionHead) -> f64 {
    head.blocks
        .iter()
        .map(|b| b.linears().into_iter().map(linear_bytes).sum::<f64>())
        .sum()
}

/// The released Faster-WAM head's rows (docs/design.md §13: Lite KV-Fusion, 10 steps) at `precision`,
/// beside the full KV-Fusion's just measured (`full`: its docking from the bf16 cache): the Lite
/// docking from an f32 and from a bf16 cache, alternating, against reading the cache once at
/// the measured bandwidth, and the whole head. Returns the ratios the targets name, and the
/// head's weight bytes.
fn released_rows(
    (cfg, precision, threads): (&head_worker::heads::action::ActionConfig, Precision, usize),
    case: &head_worker::paper::PaperCase,
    (views, kv_bytes): (&[&shm_types::KvCacheView<'_>; 2], f64),
    full: &Timing,
    roof: Roofline,
    rows: &mut Vec<Row>,
) -> Result<(serde_json::Value, f64)> {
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
    let json = serde_json::json!({
        "lite_bf16_cache_ms": from_bf16.median_ms, "lite_f32_cache_ms": from_f32.median_ms,
        "lite_bf16_over_f32": bf16_over_f32, "lite_over_full_docking": over_full,
        "lite_over_reading_the_cache_once": over_read, "whole_released_head_ms": whole.median_ms,
    });
    Ok((json, blocks_bytes(&head)))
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
            int8_gflops: before.int8_gflops.max(after.int8_gflops),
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
