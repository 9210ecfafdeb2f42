//! `[hub] external = true`: a hub of one's own (`wam_client.HubPublisher`, numpy only) takes the
//! Rust hub's place under `wamctl run`. It publishes a known cache (the tiny hub's `hub-worker
//! once` output) for every frame; the Rust action head docks on it and answers every frame, and
//! the cache every reader sees is the file's, bit for bit, in both cache dtypes; the report has
//! the external hub's hops from the stamps it wrote.

use std::process::{Command, Stdio};
use wam_tests::{bin_dir, client_script, describe, python, tiny_hub_cache, Scratch};

fn pipeline(kv_dtype: &str, frames: usize) -> String {
    format!(
        r#"
[pipeline]
frames = {frames}
rate_hz = 50.0
delivery = "lossless"
kv_dtype = "{kv_dtype}"
drain_timeout_s = 5.0
ready_timeout_s = 60.0

[frames]
latent_size = [1, 4, 4]

[producer]
external = true

[hub]
source = "model"
preset = "tiny"
text_len = 3
external = true

[heads.act]
kind = "action"
preset = "tiny"
"#
    )
}

fn serve_known_cache(kv_dtype: &str) {
    let frames = 6;
    let s = Scratch::new(&format!("external-hub-{kv_dtype}"));
    let config = s.config(&pipeline(kv_dtype, frames));
    let kv = tiny_hub_cache(&s, &config);
    let wamctl = s
        .wamctl_command(&config, &[])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start wamctl");
    let client = Command::new(python())
        .arg(client_script("external_hub.py"))
        .arg(bin_dir().join("wamctl"))
        .arg(&config)
        .arg(&s.ns)
        .arg(&kv)
        .args([&frames.to_string(), "act"])
        .output()
        .expect("run the external hub");
    let run = wamctl.wait_with_output().expect("wamctl output");
    assert!(
        client.status.success(),
        "external hub: {}",
        describe(&client)
    );
    assert!(run.status.success(), "wamctl: {}", describe(&run));
    let stdout = String::from_utf8_lossy(&client.stdout);
    assert!(stdout.contains("wrong shape is refused"), "{stdout}");
    let summary = s.summary();
    assert_eq!(summary["heads"]["act"]["received"], frames, "{summary}");
    assert_eq!(summary["heads"]["act"]["missed"], 0, "{summary}");
    assert!(
        !s.run_dir().join("logs/hub.log").exists(),
        "wamctl started no hub of its own"
    );
    // The external hub's hops, from the stamps it wrote (recorded by the first head).
    for hop in ["frame.transport", "hub.queue", "hub.compute"] {
        assert_eq!(summary["hops"][hop]["count"], frames, "{hop}: {summary}");
    }
}

#[test]
fn external_hub_publishes_a_known_f32_cache_the_action_head_docks_on() {
    serve_known_cache("f32");
}

#[test]
fn external_hub_publishes_a_known_bf16_cache_the_action_head_docks_on() {
    serve_known_cache("bf16");
}
