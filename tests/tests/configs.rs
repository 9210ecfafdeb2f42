//! The shipped configs run as a new user runs them.

use std::process::Command;
use wam_tests::{bin_dir, describe, repo_root, Scratch};

#[test]
fn wamctl_run_without_a_config_runs_the_demo() {
    let s = Scratch::new("demo");
    let out = Command::new(bin_dir().join("wamctl"))
        .current_dir(repo_root())
        .args(["run", "--frames", "5", "--ns", &s.ns, "--run-dir"])
        .arg(s.run_dir())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["config"], "configs/demo.toml", "{summary}");
    assert_eq!(summary["frames"], 5, "{summary}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("kv.transport[integrity]"), "{stdout}");
    // The default demo runs on camera frames: every frame the hub computed went through the VAE,
    // and every frame the producer published was either computed or counted as skipped by the
    // hub (`latest` delivery keeps the newest frame when the hub is busy; the gap in sequence
    // numbers is counted as `frame.transport` drops).
    let vae = summary["hops"]["hub.vae"]["count"].as_u64().unwrap_or(0);
    let computed = summary["hops"]["hub.compute"]["count"]
        .as_u64()
        .unwrap_or(0);
    let skipped = summary["hops"]["frame.transport"]["drops"]
        .as_u64()
        .unwrap_or(0);
    assert_eq!(vae, computed, "{summary}");
    assert_eq!(
        computed + skipped,
        5,
        "frames computed + skipped by the hub: {summary}"
    );
}

#[test]
fn paper_transport_moves_intact_paper_caches_to_two_heads() {
    let s = Scratch::new("paper");
    let config = repo_root().join("configs/paper-transport.toml");
    let out = s.wamctl_run(&config, &["--frames", "12"]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["frames"], 12, "{summary}");
    // 30 layers x 2 x 98 tokens x 3072 channels + 129 x 4096 context values, in bf16 (the
    // default `pipeline.kv_dtype`): 36.1 MB of K and V plus 1.1 MB of context.
    let bytes = (30 * 2 * 98 * 3072 + 129 * 4096) * 2u64;
    let lines = s.outputs("outputs.jsonl");
    for head in ["check_a", "check_b"] {
        let mine: Vec<_> = lines.iter().filter(|l| l["head"] == head).collect();
        // `latest` delivery may skip a frame under load: whatever arrived must be intact.
        assert!(!mine.is_empty(), "{head}: no output");
        // Every frame the producer published was computed by the hub or counted as skipped (the
        // gap in sequence numbers that `latest` delivery leaves when the hub is busy: this test
        // runs beside the demo tests on two cores), and every cache the hub published was either
        // received or counted as a drop by the head (a miss after the last cache leaves no gap
        // to count, hence the one spare).
        let published = summary["hops"]["hub.compute"]["count"].as_u64().unwrap();
        let skipped = summary["hops"]["frame.transport"]["drops"]
            .as_u64()
            .unwrap();
        assert_eq!(
            published + skipped,
            12,
            "frames computed + skipped by the hub: {summary}"
        );
        let received = summary["heads"][head]["received"].as_u64().unwrap();
        let drops = summary["heads"][head]["drops"].as_u64().unwrap();
        assert!(received + drops + 1 >= published, "{summary}");
        for l in mine {
            assert_eq!(l["status"], "ok", "{l}");
            assert_eq!(l["kv_bytes_read"], bytes, "{l}");
        }
    }
}

#[test]
fn every_shipped_config_parses_and_the_latent_demo_runs() {
    // Every pipeline file in configs/ is valid (the soak and the Python client one included),
    // every head table of it too, checked as `wamctl run` checks it before starting anything.
    let mut heads = 0;
    for e in std::fs::read_dir(repo_root().join("configs"))
        .unwrap()
        .flatten()
    {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "toml") {
            let cfg = wam_runtime::PipelineConfig::load(&p)
                .unwrap_or_else(|err| panic!("{}: {err}", p.display()));
            for h in &cfg.heads {
                let kv = cfg.head_expected_kv_shape(h).unwrap();
                head_worker::registry::check_head(h, kv)
                    .unwrap_or_else(|err| panic!("{}: {err}", p.display()));
                heads += 1;
            }
        }
    }
    assert!(heads >= 10, "only {heads} head tables in configs/");
    let s = Scratch::new("demo-latent");
    let config = repo_root().join("configs/demo-latent.toml");
    let out = s.wamctl_run(&config, &["--frames", "4"]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["frames"], 4, "{summary}");
    assert!(
        summary["hops"]["hub.vae"].is_null(),
        "latent frames go through no VAE: {summary}"
    );
}
