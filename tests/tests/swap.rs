//! `wamctl head swap NAME`: a new process of a head docks beside the serving one and takes over
//! between two frames; the old one exits. Lossless: no frame missed, none answered twice;
//! latest: none missed beyond the frame in flight.

use std::path::Path;
use std::time::{Duration, Instant};
use wam_tests::{bin_dir, describe, tiny_pipeline, Scratch};

const FRAMES: u64 = 60;

fn pipeline(delivery: &str, seed: u64) -> String {
    let heads = format!("[heads.act]\nkind = \"action\"\npreset = \"tiny\"\nseed = {seed}\n");
    tiny_pipeline(delivery, FRAMES, 20.0, &heads)
        .replace("source = \"synthetic\"", "source = \"model\"")
}

/// The tiny action head's seeded init at `seed`, written as a weights file.
fn seeded_weights(s: &Scratch, seed: u64) -> std::path::PathBuf {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    let text = pipeline("lossless", seed);
    let cfg = wam_runtime::PipelineConfig::parse(&text, Path::new("p.toml")).unwrap();
    let entry = cfg.head("act").unwrap();
    let kv = cfg.head_expected_kv_shape(entry).unwrap();
    let table: ActionConfig = head_worker::construct::parse(entry, &kv).unwrap();
    let mut rec = checkpoint::weights::Capture::new(checkpoint::Seeded::new(seed));
    ActionHead::load(&mut rec, table, kv, 1).unwrap();
    let path = s.dir.join(format!("act-{seed}.safetensors"));
    checkpoint::weights::save_safetensors(&path, &rec.tensors, false, None).unwrap();
    path
}

/// Starts the run, swaps `act` (`--config` with another seed, or `--weights`) once the producer
/// is publishing, waits for the run.
fn run_with_a_swap(
    s: &Scratch,
    delivery: &str,
    record: Option<&Path>,
    weights: Option<&Path>,
) -> (std::process::Output, String) {
    let config = s.config(&pipeline(delivery, 0));
    let other = s.dir.join("other.toml");
    std::fs::write(&other, pipeline(delivery, 7)).unwrap();
    let how: Vec<&std::ffi::OsStr> = match weights {
        Some(w) => vec!["--weights".as_ref(), w.as_os_str()],
        None => vec!["--config".as_ref(), other.as_os_str()],
    };
    let mut args = Vec::new();
    if let Some(r) = record {
        args.extend(["--record", r.to_str().unwrap()]);
    }
    let child = s.spawn_wamctl_run(&config, &args);
    let run_dir = s.run_dir();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !(run_dir.join("ready/producer").exists() && run_dir.join("wamctl.pid").exists()) {
        assert!(Instant::now() < deadline, "the run did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(800));
    let swap = std::process::Command::new(bin_dir().join("wamctl"))
        .args(["head", "swap", "act"])
        .args(&how)
        .arg("--run-dir")
        .arg(&run_dir)
        .output()
        .unwrap();
    let out = child.wait_with_output().unwrap();
    (out, describe(&swap))
}

fn act_seqs(s: &Scratch) -> Vec<u64> {
    s.outputs("outputs.jsonl")
        .iter()
        .filter(|l| l["head"] == "act")
        .map(|l| l["seq"].as_u64().unwrap())
        .collect()
}

fn swapped_event(summary: &serde_json::Value) -> bool {
    summary["events"].as_array().unwrap().iter().any(|e| {
        e["action"] == "swapped"
            && e["reason"]
                .as_str()
                .is_some_and(|r| r.contains("handed over between two frames"))
    })
}

#[test]
fn a_swap_in_lossless_mode_loses_no_frame_and_answers_none_twice() {
    let s = Scratch::new("swap-lossless");
    let rec = s.dir.join("rec");
    let (out, swap) = run_with_a_swap(&s, "lossless", Some(&rec), None);
    assert!(swap.contains("ok: started pid"), "{swap}");
    assert!(out.status.success(), "{}\n{swap}", describe(&out));
    let seqs = act_seqs(&s);
    assert_eq!(seqs, (0..FRAMES).collect::<Vec<_>>(), "{}", describe(&out));
    let summary = s.summary();
    assert!(swapped_event(&summary), "{summary}");
    assert_eq!(summary["heads"]["act"]["missed"], 0);
    assert_eq!(summary["hops"]["e2e[act]"]["count"], FRAMES);
    // The recorded outputs against the old weights again: identical up to the takeover frame,
    // every one from it on differs (the new process's seed).
    let replay = std::process::Command::new(bin_dir().join("wamctl"))
        .arg("replay")
        .arg(&rec)
        .args([
            "--as-fast-as-possible",
            "--ns",
            &format!("{}-r", s.ns),
            "--run-dir",
        ])
        .arg(s.dir.join("replay"))
        .output()
        .unwrap();
    let text = describe(&replay);
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with("act:"))
        .unwrap_or_else(|| panic!("{text}"));
    let first: u64 = line
        .rsplit("first differing frame ")
        .next()
        .and_then(|t| t.trim().parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    assert!(first > 0 && first < FRAMES, "{line}");
    assert!(
        line.contains(&format!("{} of {FRAMES} frames differ", FRAMES - first)),
        "{line}"
    );
}

#[test]
fn a_swap_in_latest_mode_to_other_weights_misses_at_most_the_frame_in_flight() {
    let s = Scratch::new("swap-latest");
    let weights = seeded_weights(&s, 7);
    let (out, swap) = run_with_a_swap(&s, "latest", None, Some(&weights));
    assert!(
        swap.contains("ok: started pid") && swap.contains("act-7.safetensors"),
        "{swap}"
    );
    assert!(out.status.success(), "{}\n{swap}", describe(&out));
    let seqs = act_seqs(&s);
    let mut unique = seqs.clone();
    unique.dedup();
    assert_eq!(unique, seqs, "a frame answered twice");
    assert!(
        seqs.len() as u64 >= FRAMES - 1,
        "{} of {FRAMES}",
        seqs.len()
    );
    assert!(swapped_event(&s.summary()));
}
