//! The head's command line: errors name the problem and what to do.

use std::process::Command;

fn head(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_head-worker"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A pipeline config with `heads`, in a directory removed when the returned guard drops.
fn config(heads: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::Builder::new()
        .prefix("head-cli-")
        .tempdir()
        .unwrap();
    let cfg = dir.path().join("p.toml");
    std::fs::write(&cfg, format!("[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n[frames]\nlatent_size = [1, 4, 4]\n{heads}")).unwrap();
    (dir, cfg)
}

#[test]
fn an_unknown_head_name_is_named() {
    let (_dir, cfg) = config("[heads.a]\nkind = \"checksum\"\n");
    let (ok, err) = head(&[
        "serve",
        "--config",
        cfg.to_str().unwrap(),
        "--head",
        "zzz",
        "--ns",
        "cli-head-name",
    ]);
    assert!(!ok);
    assert!(err.contains("has no [heads.zzz] table"), "{err}");
}

#[test]
fn an_unknown_kind_lists_the_known_ones() {
    let (_dir, cfg) = config("[heads.act]\nkind = \"telepathy\"\n");
    let (ok, err) = head(&[
        "serve",
        "--config",
        cfg.to_str().unwrap(),
        "--head",
        "act",
        "--ns",
        "cli-head-kind",
    ]);
    assert!(!ok);
    assert!(
        err.contains("heads.act: unknown kind \"telepathy\"")
            && err.contains("mot, affordance, progress"),
        "{err}"
    );
}
