//! Runs one stage of the paper-shape action head in a loop, for `perf record`:
//! `cargo run --release -p head-worker --example head_profile -- STAGE [iters]`, STAGE one of
//! fuse | mix (the docking's layer mix alone) | fuse_stream (mix streamed vs stored,
//! alternating) | sample | run | run_parts (run against fuse + sample timed apart, alternating)
//! | linears | attention; `PRECISION=f32` for the f32
//! path (default bf16), `KV=f32` for an f32 cache (default bf16).
use head_worker::heads::action::{ActionConfig, ActionHead};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let stage = args.get(1).map(String::as_str).unwrap_or("run");
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20);
    let threads = 2;
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    let case = head_worker::paper::PaperCase::new();
    let cfg: ActionConfig = case.head_table("action").try_into()?;
    // The paper's full KV-Fusion, whose stages this profiles.
    let cfg = ActionConfig {
        readout: Some(models::fusion::lite::Readout::KvFusion),
        ..cfg
    };
    let kv_dtype = match std::env::var("KV").as_deref() {
        Ok("f32") => shm_types::KvDtype::F32,
        _ => shm_types::KvDtype::Bf16,
    };
    let (kv, view) = (case.kv, case.view(kv_dtype));
    let precision = match std::env::var("PRECISION").as_deref() {
        Ok("f32") => models::Precision::F32,
        _ => models::Precision::Bf16,
    };
    let mut seeded = checkpoint::Seeded::new(0);
    let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
    let mut head = ActionHead::load(&mut w, cfg.clone(), kv, threads)?;
    let n = head.dock.fused_len();
    let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
    let noise = vec![0.1; cfg.horizon * cfg.action_dim];
    let mut actions = vec![0.0; cfg.horizon * cfg.action_dim];
    if stage == "linears" {
        // The step's products in the step's order, each timed on its own.
        let par = kernels::par(threads);
        let hz = cfg.horizon;
        let x = vec![0.1f32; hz * 4096];
        let mut out = vec![0.0f32; hz * 4096];
        let b = &head.blocks[0];
        let names = ["q", "k", "v", "o", "up", "down"];
        let ls = b.linears();
        let mut sums = [0.0f64; 6];
        // GAP_US: a serial stretch after each product, as the norms between them are.
        let gap_us: Option<u128> = std::env::var("GAP_US").ok().and_then(|v| v.parse().ok());
        let mut total = Vec::new();
        for it in 0..iters {
            let t0 = Instant::now();
            for (i, l) in ls.iter().enumerate() {
                let t = Instant::now();
                l.forward(&x, hz, &mut out, par);
                if let Some(gap) = gap_us {
                    let t = Instant::now();
                    while t.elapsed().as_micros() < gap {
                        std::hint::spin_loop();
                    }
                }
                if it >= 2 {
                    sums[i] += t.elapsed().as_secs_f64() * 1e3;
                }
            }
            if it >= 2 {
                total.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        let n = (iters - 2) as f64;
        for (i, name) in names.iter().enumerate() {
            let gf = ls[i].flops(hz) / (sums[i] / n * 1e-3) / 1e9;
            println!("{name}: {:.3} ms {gf:.0} GFLOP/s", sums[i] / n);
        }
        total.sort_by(f64::total_cmp);
        let fl: f64 = ls.iter().map(|l| l.flops(hz)).sum();
        println!(
            "step linears: median {:.2} ms, {:.0} GFLOP/s",
            total[total.len() / 2],
            fl / (total[total.len() / 2] * 1e-3) / 1e9
        );
        return Ok(());
    }
    if stage == "attention" {
        // One step's mixed-context attention: 32 queries over [32 action; 98 video] keys, on
        // faer's kernels (segments read in place) and on the packed kernel (the action keys
        // packed every step, as the head does), alternating.
        use kernels::attention::{
            attention, attention_packed, AttentionScratch, KvSegment, PackedKv,
        };
        let (hz, w, s) = (
            cfg.horizon,
            cfg.num_heads * cfg.head_dim,
            head.dock.tokens(),
        );
        let q: Vec<f32> = (0..hz * w).map(|i| (i as f32 * 0.01).sin()).collect();
        let kv: Vec<f32> = (0..s * w).map(|i| (i as f32 * 0.02).cos()).collect();
        let mut out = vec![0.0; hz * w];
        let mut scratch = AttentionScratch::new(cfg.num_heads, cfg.head_dim, hz, hz + s);
        let segs = [
            KvSegment {
                k: &q,
                v: &q,
                rows: hz,
                stride: w,
            },
            KvSegment {
                k: &kv,
                v: &kv,
                rows: s,
                stride: w,
            },
        ];
        let parallel = threads > 1;
        let mut packed = PackedKv::new(cfg.num_heads, cfg.head_dim, hz + s);
        packed.write(hz, &segs[1], parallel);
        let (mut faer_ms, mut packed_ms, mut write_ms) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..iters {
            let t = Instant::now();
            attention(&q, hz, w, &segs, &mut out, &mut scratch, parallel);
            faer_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            packed.write(0, &segs[0], parallel);
            write_ms.push(t.elapsed().as_secs_f64() * 1e3);
            attention_packed(&q, hz, w, &packed, &mut out, &mut scratch, parallel);
            packed_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let fl = kernels::attention::attention_flops(hz, hz + s, cfg.num_heads, cfg.head_dim);
        for (name, mut t) in [
            ("faer", faer_ms),
            ("packed", packed_ms),
            ("packed: the action keys' write", write_ms),
        ] {
            t.sort_by(f64::total_cmp);
            let med = t[t.len() / 2];
            println!(
                "attention, {name}: median {med:.3} ms, {:.1} GFLOP/s",
                fl / (med * 1e-3) / 1e9
            );
        }
        return Ok(());
    }
    if stage == "run_parts" {
        // The whole head against its two stages timed on their own, alternating.
        let (mut whole, mut parts) = (Vec::new(), Vec::new());
        for _ in 0..iters {
            let t = Instant::now();
            head.run(&view, &noise, &mut actions);
            whole.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            head.dock.fuse(&view, &mut fk, &mut fv);
            let f = t.elapsed().as_secs_f64() * 1e3;
            head.fused_k.copy_from_slice(&fk);
            head.fused_v.copy_from_slice(&fv);
            let t = Instant::now();
            head.sample(&noise, &mut actions);
            parts.push(f + t.elapsed().as_secs_f64() * 1e3);
        }
        whole.sort_by(f64::total_cmp);
        parts.sort_by(f64::total_cmp);
        println!(
            "run: median {:.2} ms; fuse + sample timed apart: {:.2} ms",
            whole[iters / 2],
            parts[iters / 2]
        );
        return Ok(());
    }
    if stage == "fuse_stream" {
        // The docking with the layer mix's streamed stores on and off, alternating.
        let (mut on, mut off) = (Vec::new(), Vec::new());
        for _ in 0..iters {
            for (stream, times) in [(true, &mut on), (false, &mut off)] {
                full(&mut head.dock).stream_mix = stream;
                let t = Instant::now();
                head.dock.fuse(&view, &mut fk, &mut fv);
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        let mut ratio: Vec<f64> = on.iter().zip(&off).map(|(a, b)| a / b).collect();
        ratio.sort_by(f64::total_cmp);
        on.sort_by(f64::total_cmp);
        off.sort_by(f64::total_cmp);
        println!(
            "fuse, mix streamed: median {:.2} ms; stored: {:.2} ms; paired ratio {:.3}",
            on[iters / 2],
            off[iters / 2],
            ratio[iters / 2]
        );
        return Ok(());
    }
    let mut times = Vec::new();
    for _ in 0..iters {
        let t = Instant::now();
        match stage {
            "fuse" => head.dock.fuse(&view, &mut fk, &mut fv),
            "mix" => full(&mut head.dock).mix(&view),
            "sample" => head.sample(&noise, &mut actions),
            _ => head.run(&view, &noise, &mut actions),
        }
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "{stage}: median {:.2} ms, min {:.2} ms",
        times[times.len() / 2],
        times[0]
    );
    Ok(())
}

/// The full KV-Fusion dock of the profiled head (built with `readout = "kv_fusion"`).
fn full(d: &mut models::fusion::lite::ActionDock) -> &mut models::fusion::full::Dock {
    d.full()
        .expect("the profile builds its head with readout = \"kv_fusion\"")
}
