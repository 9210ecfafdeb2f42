//! Instructions as text, online: a pipeline with `[text_encoder]` (the tiny UMT5 fixture of
//! `tests/data/text`) whose task the Python client switches twice while it runs. The hub asks the
//! `text-encoder` process for each new prompt and goes on with the previous one meanwhile
//! (flagged, counted); the new prompt is used from a later frame on, with the same context as
//! `wamctl prompt encode` + `convert prompts` give; nothing is dropped; and a text encoder killed
//! before the second switch is restarted by `wamctl run` and encodes it.

use checkpoint::Checkpoint;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use text_encoder::prompt::prompt_sha256;
use wam_tests::{
    bin_dir, client_script, describe, kill9, python, repo_root, tiny_text_encoder, Scratch,
};

const TEMPLATE: &str =
    "A video recorded from a robot's point of view executing the following instruction: ";

fn pipeline(frames: usize) -> String {
    let weights = repo_root().join("tests/data/text/umt5_tiny_enc_bf16.pth");
    format!(
        r#"
[pipeline]
frames = {frames}
rate_hz = 50.0
delivery = "lossless"
drain_timeout_s = 5.0
ready_timeout_s = 30.0

[frames]
latent_size = [1, 4, 4]

[producer]
external = true

[hub]
source = "model"
preset = "tiny"
text_len = 64

[hub.model]
text_dim = 64

[heads.sum]
kind = "checksum"
{}restart_backoff_s = 0.1
"#,
        tiny_text_encoder(&weights, 512)
    )
}

fn wait_for_file(path: &Path, child: &mut Child, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(90);
    while !path.exists() {
        if let Ok(Some(status)) = child.try_wait() {
            panic!("the client ended ({status}) before {what}");
        }
        assert!(Instant::now() < deadline, "no {what} within 90 s");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn a_task_switched_mid_run_is_encoded_aside_and_a_killed_text_encoder_comes_back() {
    let s = Scratch::new("text-online");
    let (n_a, n_b, n_c) = (5, 20, 300);
    let tasks = [
        "pick up the bowl",
        "open the top drawer",
        "put the cube on the plate",
    ];
    let config = s.config(&pipeline(n_a + n_b + n_c));
    let wamctl = s.spawn_wamctl_run(&config, &[]);
    let out_dir = s.dir.join("client");
    std::fs::create_dir_all(&out_dir).unwrap();
    let mut client = Command::new(python())
        .arg(client_script("switch_task.py"))
        .args([&s.ns, "sum", out_dir.to_str().unwrap()])
        .args([n_a, n_b, n_c].map(|n| n.to_string()))
        .args(tasks)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the client");
    // Before the second switch the text encoder is killed; its supervisor restarts it.
    wait_for_file(&out_dir.join("before-c"), &mut client, "the second switch");
    kill9(s.wait_ready("text-encoder"));
    std::fs::write(out_dir.join("go"), "").unwrap();
    let client = client.wait_with_output().expect("client output");
    let run = wamctl.wait_with_output().expect("wamctl output");
    assert!(client.status.success(), "client: {}", describe(&client));
    assert!(run.status.success(), "wamctl: {}", describe(&run));

    // Every frame answered, in order; each output names the prompt its KV used.
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("outputs.json")).unwrap())
            .unwrap();
    assert_eq!(records.len(), n_a + n_b + n_c);
    let field = |r: &serde_json::Value, k: &str| r[k].as_u64().unwrap_or(u64::from(r[k] == true));
    for r in &records {
        assert_eq!(field(r, "prompt_seq"), field(r, "kv_prompt_seq"), "{r}");
        assert_eq!(r["pending"], r["kv_pending"], "{r}");
    }
    // Per phase: the frames on the previous prompt (flagged) come first, then the phase's own
    // prompt to its end, numbered in the order the prompts became ready.
    let mut previous_total = 0;
    for (phase, own) in [(0, 1), (1, 2), (2, 3)] {
        let mine: Vec<&serde_json::Value> =
            records.iter().filter(|r| r["phase"] == phase).collect();
        let waiting = mine.iter().take_while(|r| r["pending"] == true).count();
        assert!(
            mine[waiting..]
                .iter()
                .all(|r| r["pending"] == false && field(r, "prompt_seq") == own),
            "phase {phase}: once its prompt is used, every later frame uses it: {mine:?}"
        );
        assert!(waiting < mine.len(), "phase {phase} never got its prompt");
        assert!(
            mine[..waiting]
                .iter()
                .all(|r| field(r, "prompt_seq") == own - 1),
            "{mine:?}"
        );
        if phase == 0 {
            assert_eq!(waiting, 0, "the first prompt is waited for");
        } else {
            assert!(
                waiting >= 1,
                "the first frame of a new task goes on with the previous prompt"
            );
        }
        previous_total += waiting;
    }
    // The report counts what the outputs show, and the new hops.
    let summary = s.summary();
    let prompts = &summary["prompts"];
    assert_eq!(prompts["encoded"], 3, "{summary}");
    assert_eq!(prompts["refused"], 0, "{summary}");
    assert_eq!(prompts["served_on_previous"], previous_total, "{summary}");
    assert_eq!(summary["hops"]["text.ready"]["count"], 3, "{summary}");
    // The killed instance may not have flushed its last second: at least the restarted one's.
    assert!(
        summary["hops"]["text.encode"]["count"]
            .as_u64()
            .unwrap_or(0)
            >= 1,
        "{summary}"
    );
    assert_eq!(summary["restarts"]["text-encoder"], 1, "{summary}");
    assert_eq!(
        summary["heads"]["sum"]["received"],
        records.len(),
        "{summary}"
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("prompts: 3 encoded"), "{stdout}");

    // The context the hub computed with for the second task is that of the offline path.
    let cache = s.dir.join("cache");
    let encode = Command::new(bin_dir().join("wamctl"))
        .args(["prompt", "encode", tasks[1], "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&cache)
        .output()
        .unwrap();
    assert!(encode.status.success(), "{}", describe(&encode));
    let converted = s.dir.join("prompts.safetensors");
    let convert = Command::new(bin_dir().join("wamctl"))
        .args(["convert", "prompts"])
        .arg(&cache)
        .arg("--out")
        .arg(&converted)
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert!(convert.status.success(), "{}", describe(&convert));
    let sha = prompt_sha256(&format!("{TEMPLATE}{}", tasks[1]));
    let (shape, offline) = Checkpoint::open(&converted)
        .unwrap()
        .tensor_any_shape(&sha)
        .unwrap();
    assert_eq!(shape, vec![64, 64]);
    let bytes = std::fs::read(out_dir.join("context_b.f32")).unwrap();
    let online: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    // The KV's context section: 64 prompt rows, then the proprio row.
    assert_eq!(online.len(), 65 * 64);
    assert!(offline.iter().any(|&v| v != 0.0));
    assert_eq!(
        online[..64 * 64]
            .iter()
            .map(|v| v.to_bits())
            .collect::<Vec<_>>(),
        offline.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        "online and offline contexts differ"
    );
}

/// Without `[text_encoder]`, a prompt the prompts file lacks is refused, naming the task and the
/// table to add; with it, an empty `[producer] task` is refused before anything starts.
#[test]
fn a_prompt_without_an_encoder_names_the_key_and_an_empty_task_is_refused() {
    let s = Scratch::new("text-refused");
    let text = pipeline(3).replace("[producer]\nexternal = true", "[producer]\ntask = \"  \"");
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(!out.status.success());
    let err = describe(&out);
    assert!(
        err.contains("producer.task") && err.contains("empty"),
        "{err}"
    );
    // A prompts file without the producer's prompt, and no [text_encoder].
    let prompts = s.dir.join("prompts.safetensors");
    checkpoint::weights::save_safetensors(
        &prompts,
        &[(prompt_sha256("another prompt"), vec![2, 64], vec![0.5; 128])],
        false,
        None,
    )
    .unwrap();
    let cut = text.find("[text_encoder]").unwrap();
    let text = text[..cut]
        .replace(
            "task = \"  \"",
            "task = \"stack the blocks\"\noutputs = \"outputs.jsonl\"",
        )
        .replace(
            "text_len = 64\n\n[hub.model]",
            &format!(
                "text_len = 64\nprompts = \"{}\"\n\n[hub.model]",
                prompts.display()
            ),
        );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &["--frames", "3"]);
    let log = std::fs::read_to_string(s.run_dir().join("logs/hub.log")).unwrap_or_default();
    assert!(
        log.contains("stack the blocks") && log.contains("[text_encoder]"),
        "{}\n--- hub.log\n{log}",
        describe(&out)
    );
    let outputs = s.outputs("outputs.jsonl");
    assert_eq!(outputs.len(), 3, "every refused frame is answered");
    assert!(
        outputs.iter().all(|o| o["status"] == "input_rejected"),
        "{outputs:?}"
    );
}
