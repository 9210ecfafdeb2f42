//! The hub's command line: errors name the problem and what to do.

use std::process::Command;

fn hub(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_hub-worker"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_missing_config_is_named() {
    let (ok, err) = hub(&[
        "serve",
        "--config",
        "/nonexistent/pipeline.toml",
        "--ns",
        "cli-hub-missing",
    ]);
    assert!(!ok);
    assert!(
        err.contains("cannot read pipeline config /nonexistent/pipeline.toml"),
        "{err}"
    );
}

#[test]
fn the_model_source_says_it_is_not_built_yet() {
    let dir = std::env::temp_dir().join(format!("hub-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("p.toml");
    std::fs::write(&cfg, "[hub]\nsource = \"model\"\npreset = \"tiny\"\n[frames]\nlatent_size = [1, 4, 4]\n[heads.a]\nkind = \"checksum\"\n").unwrap();
    let (ok, err) = hub(&[
        "serve",
        "--config",
        cfg.to_str().unwrap(),
        "--ns",
        "cli-hub-model",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(!ok);
    assert!(
        err.contains("not built yet") && err.contains("source = \"synthetic\""),
        "{err}"
    );
}

#[test]
fn once_says_it_is_not_built_yet() {
    let (ok, err) = hub(&[
        "once",
        "--config",
        "c.toml",
        "--input",
        "obs.safetensors",
        "--output",
        "kv.safetensors",
    ]);
    assert!(!ok);
    assert!(err.contains("not built yet"), "{err}");
}
