//! `wamctl run --record` and `wamctl replay`: a tiny model pipeline recorded, replayed from its
//! frames and from its KV caches (no hub), bit for bit, and against other weights.

use wam_tests::{bin_dir, describe, tiny_pipeline, Scratch};

const FRAMES: u64 = 10;

fn pipeline() -> String {
    let heads =
        "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n\n[heads.sum]\nkind = \"checksum\"\n";
    tiny_pipeline("lossless", FRAMES, 40.0, heads)
        .replace("source = \"synthetic\"", "source = \"model\"")
        .replace("[frames]", "record_kv = true\n\n[frames]")
}

fn replay(s: &Scratch, rec: &std::path::Path, tag: &str, args: &[&str]) -> std::process::Output {
    std::process::Command::new(bin_dir().join("wamctl"))
        .arg("replay")
        .arg(rec)
        .args(["--ns", &format!("{}-{tag}", s.ns), "--run-dir"])
        .arg(s.dir.join(format!("run-{tag}")))
        .args(args)
        .env("RUST_LOG", "info")
        .output()
        .expect("run wamctl replay")
}

#[test]
fn a_recorded_run_replays_bit_for_bit_from_its_frames_and_from_its_kv_without_a_hub() {
    let s = Scratch::new("replay");
    let config = s.config(&pipeline());
    let rec = s.dir.join("rec");
    let out = s.wamctl_run(&config, &["--record", rec.to_str().unwrap()]);
    assert!(out.status.success(), "{}", describe(&out));

    // The recording holds every frame, output and cache, and its outputs are what the producer got.
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(rec.join("recording.json")).unwrap()).unwrap();
    for stream in ["frames", "kv", "heads/act", "heads/sum"] {
        assert_eq!(manifest["streams"][stream]["records"], FRAMES, "{manifest}");
        assert_eq!(manifest["streams"][stream]["dropped"], 0, "{manifest}");
    }
    assert_eq!(manifest["kv_dtype"], "bf16");
    let index: Vec<serde_json::Value> = std::fs::read_to_string(rec.join("heads/act.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let bin = std::fs::read(rec.join("heads/act.bin")).unwrap();
    let produced: Vec<serde_json::Value> = s
        .outputs("outputs.jsonl")
        .into_iter()
        .filter(|l| l["head"] == "act")
        .collect();
    assert_eq!(index.len(), produced.len());
    for (line, got) in index.iter().zip(&produced) {
        assert_eq!(line["seq"], got["seq"]);
        let (off, n) = (
            line["offset"].as_u64().unwrap() as usize,
            line["bytes"].as_u64().unwrap() as usize,
        );
        let values: Vec<f32> = bin[off..off + n]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let expected: Vec<f32> = got["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(values, expected, "frame {}", line["seq"]);
    }

    // From the recorded frames, through a hub again.
    let out = replay(&s, &rec, "frames", &[]);
    let text = describe(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains(&format!("act: identical ({FRAMES} frames)")),
        "{text}"
    );
    assert!(
        text.contains(&format!("sum: identical ({FRAMES} frames)")),
        "{text}"
    );

    // From the recorded caches straight to the heads: no hub runs.
    let out = replay(&s, &rec, "kv", &["--kv", "--as-fast-as-possible"]);
    let text = describe(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains(&format!("act: identical ({FRAMES} frames)")),
        "{text}"
    );
    assert!(
        !s.dir.join("run-kv/logs/hub.log").exists(),
        "a hub ran in a --kv replay"
    );
    assert!(s.dir.join("run-kv/logs/head-act.log").exists());

    // The same caches to the action head with other weights (another seed): the difference shows.
    let other = s.dir.join("other.toml");
    std::fs::write(
        &other,
        pipeline().replace(
            "kind = \"action\"\npreset = \"tiny\"\n",
            "kind = \"action\"\npreset = \"tiny\"\nseed = 7\n",
        ),
    )
    .unwrap();
    let out = replay(
        &s,
        &rec,
        "other",
        &["--kv", "--config", other.to_str().unwrap()],
    );
    let text = describe(&out);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("act: 10 of 10 frames differ"), "{text}");
    assert!(text.contains("first differing frame 0"), "{text}");
    assert!(
        text.contains(&format!("sum: identical ({FRAMES} frames)")),
        "{text}"
    );
    // Within a tolerance larger than the difference, it passes.
    let out = replay(
        &s,
        &rec,
        "tolerant",
        &[
            "--kv",
            "--config",
            other.to_str().unwrap(),
            "--tolerance",
            "1e9",
        ],
    );
    assert!(out.status.success(), "{}", describe(&out));
}

#[test]
fn a_replay_with_kv_refuses_a_recording_without_caches_naming_the_key() {
    let s = Scratch::new("replay-nokv");
    let config = s.config(&tiny_pipeline(
        "lossless",
        3,
        40.0,
        "[heads.sum]\nkind = \"checksum\"\n",
    ));
    let rec = s.dir.join("rec");
    let out = s.wamctl_run(&config, &["--record", rec.to_str().unwrap()]);
    assert!(out.status.success(), "{}", describe(&out));
    let out = replay(&s, &rec, "kv", &["--kv"]);
    let text = describe(&out);
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("record_kv = true"), "{text}");
    // Its frames replay through the synthetic hub to identical checksums.
    let out = replay(&s, &rec, "frames", &["--as-fast-as-possible"]);
    let text = describe(&out);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("sum: identical (3 frames)"), "{text}");
}
