//! The soak of `configs/soak.toml`: lossless, through the tiny model hub and two heads. A short
//! form (20 000 frames, about 20 s) runs with every `cargo test`; the full one (100 000 frames,
//! about two minutes) is ignored by default: `cargo test --release -p wam-tests --test soak --
//! --ignored` (`WAM_SOAK_FRAMES=N` changes its length).

use std::path::PathBuf;
use wam_tests::{describe, Scratch};

#[test]
#[ignore = "soak: about two minutes; run with --ignored"]
fn soak_100k_frames_keeps_memory_files_and_shm_flat_and_loses_nothing() {
    let frames = std::env::var("WAM_SOAK_FRAMES")
        .map_or(100_000, |f| f.parse().expect("WAM_SOAK_FRAMES is a number"));
    soak(frames);
}

/// The same checks over 20 000 frames (about 20 s), in every test run. Shorter runs measure
/// the processes' one-time allocations rather than growth: over 5 000 frames the hub's private
/// memory rose 220 to 560 KiB after its warm sample (with 1 000 or 3 000 warm-up frames alike),
/// over 20 000 and 100 000 by under 128 KiB.
#[test]
fn soak_20k_frames_keeps_memory_files_and_shm_flat_and_loses_nothing() {
    soak(20_000);
}

fn soak(frames: u64) {
    let s = Scratch::new(&format!("soak-{frames}"));
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/soak.toml");
    let out = s.wamctl_run(&config, &["--frames", &frames.to_string()]);
    assert!(out.status.success(), "{}", describe(&out));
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
        // Resident memory (the measure): under 1 % growth after warm-up. A short run
        // still touches pages for the first time after its warm sample (the hub: +328 to +564
        // KiB of 10 MB over 5 000 frames, against under 1 % over 100 000: the growth does not
        // scale with the frames), so it may grow by up to 1 MiB; the private-memory check below
        // bounds a leak per frame.
        let (a, b) = (
            warm["rss_kib"].as_f64().unwrap(),
            end["rss_kib"].as_f64().unwrap(),
        );
        let first_touch = if frames < 100_000 { 1024.0 } else { 0.0 };
        assert!(
            a > 0.0 && b <= (a * 1.01).max(a + first_touch),
            "{process}: resident memory grew from {a} to {b} KiB over {frames} frames"
        );
        // Private memory is only ~2.5 MB, so 1 % is a single page; what a leak looks like is
        // growth with the frame count. Measured: +40 KiB over 30 000 frames and +44-48 KiB over
        // 100 000 (one-time allocations after the warm sample), so 128 KiB over 100 000 frames
        // catches any leak of 2 bytes a frame or more. A short run under load still makes some
        // of those one-time allocations after its warm sample (fresh-clone CI runs beside the
        // other tests, 20 000 frames: +132 KiB for the integrity head, +568 KiB for the hub, whose
        // histogram logs' buffers grow with the number of distinct latencies a loaded machine
        // produces): 2 MiB there, which a leak of 105 bytes a frame still exceeds.
        let (a, b) = (
            warm["rss_anon_kib"].as_f64().unwrap(),
            end["rss_anon_kib"].as_f64().unwrap(),
        );
        let bound = if frames < 100_000 {
            2048.0
        } else {
            128.0 * (frames as f64 / 100_000.0)
        };
        assert!(
            a > 0.0 && b - a <= bound,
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
