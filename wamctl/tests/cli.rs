//! `wamctl`'s command line: refusals that happen before any process starts.

use std::process::Command;

fn wamctl(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_wamctl"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn report_of_a_directory_that_is_no_run() {
    let (code, err) = wamctl(&["report", "/nonexistent-run"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("/nonexistent-run/run.json") && err.contains("wamctl run"),
        "{err}"
    );
}

#[test]
fn a_core_that_does_not_exist_is_refused_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("wamctl-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("p.toml");
    std::fs::write(&cfg, "[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\ncores = [4096]\n[frames]\nlatent_size = [1, 4, 4]\n[heads.a]\nkind = \"checksum\"\n").unwrap();
    let run_dir = dir.join("run");
    let (code, err) = wamctl(&[
        "run",
        cfg.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    assert!(!run_dir.exists(), "nothing may start for a bad config");
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(code, 2);
    assert!(
        err.contains("hub.cores") && err.contains("core 4096 does not exist"),
        "{err}"
    );
}

#[test]
fn unknown_bench_suites_are_refused_by_name() {
    let (code, err) = wamctl(&["bench", "nonsense"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("invalid value 'nonsense'")
            && err.contains("transport")
            && err.contains("peer"),
        "{err}"
    );
}

#[test]
fn abi_lists_every_header() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_wamctl"))
        .arg("abi")
        .output()
        .unwrap();
    assert!(out.status.success());
    let abi: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = abi["headers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["type_name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["wam::FrameHeader", "wam::KvHeader", "wam::HeadOutputHeader"]
    );
    assert_eq!(abi["headers"][0]["size"], 1264);
    assert_eq!(abi["abi_version"], 4);
}
