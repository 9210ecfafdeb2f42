//! A head defined outside head-worker's registry (`head-worker/examples/minimal_head.rs`, a
//! binary of its own on `head_worker::serve::run_head`) docks through the `DockedHead` trait on a
//! real hub over real shared memory, started by `wamctl run` from its table's `command`.

use shm_types::pattern;
use wam_runtime::PipelineConfig;
use wam_tests::{bin_dir, describe, tiny_pipeline, Scratch};

/// The mean-of-layer-0-V head (`head-worker/examples/minimal_head.rs`), started by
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
