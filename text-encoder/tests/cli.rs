//! The `text-encoder` binary as `wamctl run` starts it: a pipeline file it cannot use is a clear
//! error naming the problem. (Being an integration test of this package, it also makes
//! `cargo test --workspace` build the binary the cross-process tests start.)

use std::process::Command;

fn text_encoder(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_text-encoder"))
        .args(args)
        .output()
        .expect("run text-encoder")
}

#[test]
fn a_missing_pipeline_file_or_table_is_named() {
    let dir = std::env::temp_dir().join(format!("text-encoder-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let missing = dir.join("missing.toml");
    let out = text_encoder(&["serve", "--config", missing.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing.toml"), "{err}");
    // A pipeline without [text_encoder]: nothing to encode with.
    let config = dir.join("pipeline.toml");
    std::fs::write(
        &config,
        "[hub]\npreset = \"tiny\"\n[heads.sum]\nkind = \"checksum\"\n",
    )
    .unwrap();
    let out = text_encoder(&[
        "serve",
        "--config",
        config.to_str().unwrap(),
        "--run-dir",
        dir.join("run").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no [text_encoder] table"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
