//! The producer's command line: a bad config is refused with the field named.

use std::process::Command;

#[test]
fn a_bad_config_field_is_named() {
    let dir = std::env::temp_dir().join(format!("producer-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("p.toml");
    std::fs::write(&cfg, "[pipeline]\nrate_hz = -3.0\n[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n[frames]\nlatent_size = [1, 4, 4]\n[heads.a]\nkind = \"checksum\"\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_producer"))
        .args([
            "serve",
            "--config",
            cfg.to_str().unwrap(),
            "--ns",
            "cli-producer",
        ])
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("pipeline.rate_hz") && err.contains("-3"),
        "{err}"
    );
}
