//! The soak of `configs/soak.toml`: 100 000 frames, lossless, through the tiny model hub and two
//! heads. Ignored by default (about two minutes); run it with
//! `cargo test --release -p wam-tests --test soak -- --ignored` (`WAM_SOAK_FRAMES=N` changes the
//! length; runs much shorter than 100 000 frames are still touching histogram pages for the first
//! time when sampled warm, and may show that as growth).

use std::path::PathBuf;
use wam_tests::{describe, Scratch};

#[test]
#[ignore = "soak: about two minutes; run with --ignored"]
fn soak_100k_frames_keeps_memory_files_and_shm_flat_and_loses_nothing() {
    let s = Scratch::new("soak");
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/soak.toml");
    let frames = std::env::var("WAM_SOAK_FRAMES").unwrap_or_else(|_| "100000".into());
    let out = s.wamctl_run(&config, &["--frames", &frames]);
    assert!(out.status.success(), "{}", describe(&out));
    let frames: u64 = frames.parse().expect("WAM_SOAK_FRAMES is a number");
    let summary = s.summary();
    assert_eq!(summary["frames"], frames, "{summary}");
    for (name, h) in summary["heads"].as_object().unwrap() {
        assert_eq!(h["received"], frames, "head {name}: {summary}");
        assert_eq!(h["missed"], 0, "head {name}: {summary}");
        assert_eq!(h["drops"], 0, "head {name}: {summary}");
    }
    let resources = summary["resources"].as_array().unwrap();
    let sample = |process: &str, when: &str| {
        resources
            .iter()
            .find(|r| r["process"] == process && r["when"] == when)
            .unwrap_or_else(|| panic!("no {when} sample of {process}: {summary}"))
    };
    for process in ["hub", "head-action", "head-integrity", "producer"] {
        let (warm, end) = (sample(process, "warm"), sample(process, "end"));
        // Resident memory (the measure): under 1 % growth after warm-up.
        let (a, b) = (
            warm["rss_kib"].as_f64().unwrap(),
            end["rss_kib"].as_f64().unwrap(),
        );
        assert!(
            a > 0.0 && b <= a * 1.01,
            "{process}: resident memory grew from {a} to {b} KiB"
        );
        // Private memory is only ~2.5 MB, so 1 % is a single page; what a leak looks like is
        // growth with the frame count. Measured: +40 KiB over 30 000 frames and +44-48 KiB over
        // 100 000 (one-time allocations after the warm sample), so 128 KiB over 100 000 frames
        // catches any leak of 2 bytes a frame or more.
        let (a, b) = (
            warm["rss_anon_kib"].as_f64().unwrap(),
            end["rss_anon_kib"].as_f64().unwrap(),
        );
        let frames_k = frames as f64 / 1000.0;
        assert!(
            a > 0.0 && b - a <= 128.0 * (frames_k / 100.0).max(1.0),
            "{process}: private memory grew from {a} to {b} KiB over {frames} frames"
        );
        assert!(
            end["open_fds"].as_u64() <= warm["open_fds"].as_u64(),
            "{process}: open files grew: {warm} -> {end}"
        );
        assert!(
            end["dev_shm_bytes"].as_u64() <= warm["dev_shm_bytes"].as_u64(),
            "{process}: /dev/shm grew: {warm} -> {end}"
        );
    }
}
