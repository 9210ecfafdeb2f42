//! A head defined here, outside head-worker's registry, docks through the `DockedHead` trait and
//! `head_worker::serve::run_head` on a real hub over real shared memory.

use head_worker::head::{DockedHead, HeadError, HeadOutcome};
use shm_types::{pattern, KvCacheView, KvShape, OutputStatus};
use std::process::Command;
use std::time::{Duration, Instant};
use wam_runtime::{PipelineConfig, ServeArgs};
use wam_tests::{bin_dir, describe, tiny_pipeline, Scratch};

/// Publishes the mean of layer 0's V: small enough to check by hand (from the pipeline's default
/// bf16 cache: `iter` widens each value as it reads it).
struct MeanOfFirstV {
    kv: KvShape,
}

impl DockedHead for MeanOfFirstV {
    fn kind(&self) -> &'static str {
        "mean-test"
    }
    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }
    fn output_shape(&self) -> &[u32] {
        &[1]
    }
    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        let v = kv.v(0);
        out[0] = (v.iter().map(f64::from).sum::<f64>() / v.len() as f64) as f32;
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: v.bytes() as u64,
        })
    }
}

#[test]
fn a_head_defined_outside_head_worker_docks_through_the_trait() {
    let s = Scratch::new("external");
    // `kind` is not in head-worker's registry: only this test knows the head.
    // The hub's synthetic source: the head says it reads that (it checks the pattern's mean).
    let text = tiny_pipeline(
        "lossless",
        10,
        50.0,
        "[heads.ext]\nkind = \"mean-test\"\naccept_synthetic = true\n",
    );
    let config = s.config(&text);
    let cfg = PipelineConfig::parse(&text, &config).unwrap();
    let shape = cfg.hub_kv_shape().unwrap();
    let run_dir = s.run_dir();
    std::fs::create_dir_all(&run_dir).unwrap();
    let serve = |bin: &str, extra: &[&str]| {
        Command::new(bin_dir().join(bin))
            .arg("serve")
            .arg("--config")
            .arg(&config)
            .args(["--ns", &s.ns, "--run-dir"])
            .arg(&run_dir)
            .args(extra)
            .spawn()
            .unwrap()
    };
    let mut hub = serve("hub-worker", &[]);
    let args = ServeArgs {
        config: config.clone(),
        ns: Some(s.ns.clone()),
        run_dir: run_dir.clone(),
        cores: None,
    };
    let (tx, rx) = std::sync::mpsc::channel();
    let head = std::thread::spawn(move || {
        let worker = args.start("head-ext", |_| None).unwrap();
        tx.send(worker.stop.clone()).unwrap();
        head_worker::serve::run_head("ext", &mut MeanOfFirstV { kv: shape }, worker)
    });
    let stop = rx.recv().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !(run_dir.join("ready/hub").exists() && run_dir.join("ready/head-ext").exists()) {
        assert!(
            Instant::now() < deadline,
            "hub or external head never became ready"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let producer = serve("producer", &[]).wait_with_output().unwrap();
    stop.set();
    let head_result = head.join().unwrap();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(hub.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    hub.wait().unwrap();
    assert!(producer.status.success(), "{}", describe(&producer));
    assert!(head_result.is_ok(), "{head_result:?}");

    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 10);
    let layout = shape.layout();
    for l in &lines {
        let seq = l["seq"].as_u64().unwrap();
        let f = pattern::frame_values(seq);
        let v0 = layout.section(0, shm_types::KvPart::V);
        // The hub stores the pattern rounded to bf16 (`pipeline.kv_dtype` defaults to bf16).
        let bf16 = |x: f32| shm_types::dtype::from_bf16(shm_types::dtype::to_bf16(x));
        let want = v0.clone().map(|i| f64::from(bf16(f(i)))).sum::<f64>() / v0.len() as f64;
        let got = l["values"][0].as_f64().unwrap();
        assert!((got - want).abs() < 1e-6, "frame {seq}: {got} vs {want}");
    }
}

/// The same head as a binary of its own (`head-worker/examples/minimal_head.rs`), started by
/// `wamctl run` from `[heads.mean] command = [...]`: pinned, supervised, stopped and reported
/// like any head, its outputs the mean of each frame's layer-0 V.
#[test]
fn wamctl_run_starts_a_head_binary_of_its_own() {
    let exe = bin_dir().join("examples/minimal_head");
    assert!(
        exe.exists(),
        "{} is missing: `cargo test --workspace` builds it (or `cargo build --release --example minimal_head`)",
        exe.display()
    );
    let s = Scratch::new("command");
    let heads = format!(
        "[heads.mean]\nkind = \"mean\"\ncommand = [\"{}\"]\naccept_synthetic = true\n\n[heads.sum]\nkind = \"checksum\"\n",
        exe.display()
    );
    let text = tiny_pipeline("lossless", 10, 50.0, &heads);
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    for h in ["mean", "sum"] {
        assert_eq!(summary["heads"][h]["received"], 10, "{h}: {summary}");
        assert_eq!(
            summary["hops"][format!("e2e[{h}]")]["count"],
            10,
            "{h}: {summary}"
        );
    }
    assert!(s.run_dir().join("logs/head-mean.log").exists());
    let shape = PipelineConfig::parse(&text, &config)
        .unwrap()
        .hub_kv_shape()
        .unwrap();
    let v0 = shape.layout().section(0, shm_types::KvPart::V);
    let bf16 = |x: f32| shm_types::dtype::from_bf16(shm_types::dtype::to_bf16(x));
    let lines = s.outputs("outputs.jsonl");
    let mine: Vec<_> = lines.iter().filter(|l| l["head"] == "mean").collect();
    assert_eq!(mine.len(), 10);
    for l in mine {
        let seq = l["seq"].as_u64().unwrap();
        let f = pattern::frame_values(seq);
        let want = v0.clone().map(|i| f64::from(bf16(f(i)))).sum::<f64>() / v0.len() as f64;
        let got = l["values"][0].as_f64().unwrap();
        assert!((got - want).abs() < 1e-6, "frame {seq}: {got} vs {want}");
    }
}
