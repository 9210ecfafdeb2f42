//! The whole pipeline as separate processes over real iceoryx2 shared memory.

use shm_types::KvDtype;
use std::collections::BTreeSet;
use std::time::{Duration, Instant};
use wam_runtime::PipelineConfig;
use wam_tests::{describe, tiny_pipeline, Scratch};

const TWO_CHECKSUM_HEADS: &str = r#"
[heads.a]
kind = "checksum"

[heads.b]
kind = "checksum"
"#;

/// The default cache (bf16): every head checks the bf16 pattern bit for bit.
#[test]
fn lossless_run_delivers_every_byte_of_every_frame_to_both_heads() {
    lossless_run_in(KvDtype::Bf16);
}

#[test]
fn lossless_run_delivers_every_byte_of_an_f32_cache_too() {
    lossless_run_in(KvDtype::F32);
}

fn lossless_run_in(kv_dtype: KvDtype) {
    let s = Scratch::new(&format!("lossless-{kv_dtype}"));
    let text = tiny_pipeline("lossless", 50, 200.0, TWO_CHECKSUM_HEADS).replace(
        "[pipeline]\n",
        &format!("[pipeline]\nkv_dtype = \"{kv_dtype}\"\n"),
    );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));

    let expected_bytes = PipelineConfig::parse(&text, &config)
        .unwrap()
        .hub_kv_shape()
        .unwrap()
        .layout()
        .total_bytes(kv_dtype) as u64;
    let summary = s.summary();
    assert_eq!(summary["frames"], 50, "{summary}");
    let hops = summary["hops"].as_object().unwrap();
    let mut names: Vec<String> = vec![
        "frame.transport".into(),
        "hub.queue".into(),
        "hub.compute".into(),
    ];
    for h in ["a", "b"] {
        for hop in ["kv.transport", "head.compute", "output.transport", "e2e"] {
            names.push(format!("{hop}[{h}]"));
        }
    }
    assert_eq!(hops.len(), names.len(), "{summary}");
    for n in &names {
        let hop = &hops[n];
        assert_eq!(hop["count"], 50, "hop {n}: {hop}");
        assert_eq!(hop["drops"], 0, "hop {n}: {hop}");
        assert!(hop["p50_us"].as_f64().unwrap() > 0.0, "hop {n}: {hop}");
        assert!(
            hop["max_us"].as_f64().unwrap() >= hop["p99_us"].as_f64().unwrap(),
            "hop {n}: {hop}"
        );
        let file = s
            .run_dir()
            .join("hgrm")
            .join(format!("{}.hgrm", n.replace('[', ".").replace(']', "")));
        assert!(file.exists(), "{} missing", file.display());
    }
    for h in ["a", "b"] {
        let head = &summary["heads"][h];
        assert_eq!(head["received"], 50, "{summary}");
        assert_eq!(head["published"], 50, "{summary}");
        assert_eq!(head["drops"], 0, "{summary}");
    }
    assert!(s.run_dir().join("percentiles.svg").exists());

    // `wamctl report` re-prints the same run from its logs.
    let again = std::process::Command::new(wam_tests::bin_dir().join("wamctl"))
        .arg("report")
        .arg(s.run_dir())
        .output()
        .unwrap();
    assert!(again.status.success(), "{}", describe(&again));
    let table = String::from_utf8_lossy(&again.stdout);
    let row = table
        .lines()
        .find(|l| l.starts_with("kv.transport[b]"))
        .expect("kv.transport[b] row");
    assert_eq!(row.split_whitespace().nth(1), Some("50"), "{table}");

    // Every head verified every byte of every frame: one ok line per (head, frame).
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 100);
    for h in ["a", "b"] {
        let mine: Vec<_> = lines.iter().filter(|l| l["head"] == h).collect();
        let seqs: BTreeSet<u64> = mine.iter().map(|l| l["seq"].as_u64().unwrap()).collect();
        assert_eq!(seqs, (0..50).collect(), "head {h}");
        for l in mine {
            assert_eq!(l["status"], "ok", "{l}");
            assert_eq!(l["values"][0], 1.0, "{l}");
            assert_eq!(l["values"][1], 0.0, "{l}");
            assert_eq!(l["kv_bytes_read"], expected_bytes, "{l}");
        }
    }
}

#[test]
fn a_head_expecting_another_shape_refuses_while_the_hub_serves_the_other() {
    let s = Scratch::new("mismatch");
    let heads = r#"
[heads.good]
kind = "checksum"

[heads.bad]
kind = "checksum"
hub_preset = "demo"
"#;
    let config = s.config(&tiny_pipeline("lossless", 30, 100.0, heads));
    let out = s.wamctl_run(&config, &[]);
    assert!(!out.status.success(), "{}", describe(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("head-bad"), "{}", describe(&out));
    assert!(stderr.contains("refuses to dock"), "{}", describe(&out));
    // Both shapes are named: what the head expects (demo: 30 layers) and what the hub publishes (tiny: 2).
    assert!(
        stderr.contains("expects 30 layers x 98 tokens") || stderr.contains("expects 30 layers"),
        "{}",
        describe(&out)
    );
    assert!(
        stderr.contains("publishes 2 layers x 4 tokens"),
        "{}",
        describe(&out)
    );
    assert!(
        !stderr.contains("head-good ("),
        "the good head must not fail: {}",
        describe(&out)
    );

    let summary = s.summary();
    assert_eq!(summary["heads"]["good"]["received"], 30, "{summary}");
    assert_eq!(summary["hops"]["e2e[good]"]["count"], 30, "{summary}");
    assert_eq!(summary["hops"]["hub.compute"]["count"], 30, "{summary}");
    assert_eq!(summary["heads"]["bad"]["published"], 0, "{summary}");
    let failures = summary["failures"].as_array().unwrap();
    assert_eq!(failures.len(), 1, "{summary}");
}

#[test]
fn a_head_killed_mid_run_makes_the_run_fail_naming_it() {
    let s = Scratch::new("kill");
    let config = s.config(&tiny_pipeline("lossless", 400, 100.0, TWO_CHECKSUM_HEADS));
    let mut child = s.spawn_wamctl_run(&config, &[]);
    let ready = s.run_dir().join("ready");
    let deadline = Instant::now() + Duration::from_secs(30);
    // Wait until the producer runs, then kill head b with SIGKILL.
    while !ready.join("producer").exists() {
        assert!(Instant::now() < deadline, "pipeline never became ready");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(800));
    let pid: i32 = std::fs::read_to_string(ready.join("head-b"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();

    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("wamctl did not finish within 60 s after a head was killed");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = child.wait_with_output().unwrap();
    assert!(!status.success(), "{}", describe(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(&format!(
            "head-b (head-worker, pid {pid}) was killed by SIGKILL"
        )),
        "{}",
        describe(&out)
    );

    // The surviving head lost nothing (lossless), and the hub kept serving to the end.
    let summary = s.summary();
    assert_eq!(summary["heads"]["a"]["received"], 400, "{summary}");
    assert_eq!(summary["hops"]["e2e[a]"]["count"], 400, "{summary}");
    assert!(
        summary["heads"]["b"]["received"].as_u64().unwrap() < 400,
        "{summary}"
    );
}

#[test]
fn spin_wakeup_delivers_every_frame_too() {
    let s = Scratch::new("spin");
    let text = tiny_pipeline("lossless", 20, 100.0, "[heads.a]\nkind = \"checksum\"\n").replace(
        "delivery = \"lossless\"",
        "delivery = \"lossless\"\nwakeup = \"spin\"",
    );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["hops"]["e2e[a]"]["count"], 20, "{summary}");
    assert_eq!(summary["heads"]["a"]["received"], 20, "{summary}");
    assert!(s
        .outputs("outputs.jsonl")
        .iter()
        .all(|l| l["status"] == "ok"));
}

#[test]
fn the_model_hub_serves_finite_kv_to_a_docked_head() {
    let s = Scratch::new("model");
    let text = tiny_pipeline("lossless", 20, 100.0, "[heads.a]\nkind = \"checksum\"\n")
        .replace("source = \"synthetic\"", "source = \"model\"");
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["hops"]["hub.compute"]["count"], 20, "{summary}");
    assert_eq!(summary["heads"]["a"]["received"], 20, "{summary}");
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 20);
    assert!(
        lines.iter().all(|l| l["status"] == "ok"),
        "every KV value finite"
    );
    let hub_log = std::fs::read_to_string(s.run_dir().join("logs/hub.log")).unwrap();
    assert!(hub_log.contains("seeded-random init"), "{hub_log}");
    assert!(
        hub_log.contains("derived from the prompt's hash"),
        "{hub_log}"
    );
}

#[test]
fn the_action_head_docks_on_the_model_hub_and_publishes_action_chunks() {
    let s = Scratch::new("action");
    let heads =
        "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n\n[heads.a]\nkind = \"checksum\"\n";
    let text = tiny_pipeline("lossless", 15, 50.0, heads)
        .replace("source = \"synthetic\"", "source = \"model\"");
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    for hop in [
        "kv.transport[act]",
        "head.compute[act]",
        "output.transport[act]",
        "e2e[act]",
    ] {
        assert_eq!(summary["hops"][hop]["count"], 15, "{hop}: {summary}");
    }
    let lines = s.outputs("outputs.jsonl");
    let chunks: Vec<_> = lines.iter().filter(|l| l["head"] == "act").collect();
    assert_eq!(chunks.len(), 15);
    for l in &chunks {
        // The tiny preset: horizon 4 x action_dim 3, normalized actions.
        assert_eq!(l["shape"], serde_json::json!([4, 3]), "{l}");
        let v = l["values"].as_array().unwrap();
        assert_eq!(v.len(), 12);
        assert!(
            v.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)),
            "{l}"
        );
    }
    // Every frame draws its own noise: chunks differ.
    assert_ne!(chunks[0]["values"], chunks[1]["values"]);
}

#[test]
fn four_heads_on_one_hub_get_every_frame_in_lossless_mode() {
    let s = Scratch::new("four");
    let heads = "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n\n[heads.aff]\nkind = \"affordance\"\npreset = \"tiny\"\n\n[heads.prog]\nkind = \"progress\"\npreset = \"tiny\"\n\n[heads.mot]\nkind = \"mot\"\npreset = \"tiny\"\n";
    let text = tiny_pipeline("lossless", 12, 50.0, heads)
        .replace("source = \"synthetic\"", "source = \"model\"");
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    for h in ["act", "mot", "aff", "prog"] {
        assert_eq!(summary["heads"][h]["received"], 12, "{h}: {summary}");
        assert_eq!(
            summary["hops"][format!("e2e[{h}]")]["count"],
            12,
            "{h}: {summary}"
        );
    }
    let lines = s.outputs("outputs.jsonl");
    for l in lines.iter().filter(|l| l["head"] == "aff") {
        // tiny frames: latent 1 x 4 x 4 -> grid 1 x 2 x 2 -> a 2 x 2 heatmap summing to 1.
        assert_eq!(l["shape"], serde_json::json!([2, 2]), "{l}");
        let sum: f64 = l["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .sum();
        assert!((sum - 1.0).abs() < 1e-4, "{l}");
    }
    for l in lines.iter().filter(|l| l["head"] == "prog") {
        let p = l["values"][0].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&p), "{l}");
    }
    // The sampling heads (the action head and the MoT baseline): every chunk ok, [H, action_dim]
    // of finite values, not all zero, and each frame's its own (the noise is seeded per frame).
    for h in ["act", "mot"] {
        let chunks: Vec<Vec<f64>> = lines
            .iter()
            .filter(|l| l["head"] == h)
            .map(|l| {
                assert_eq!(l["status"], "ok", "{l}");
                assert_eq!(l["shape"], serde_json::json!([4, 3]), "{l}");
                l["values"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            })
            .collect();
        assert_eq!(chunks.len(), 12, "{h}");
        for c in &chunks {
            assert!(
                c.iter().all(|v| v.is_finite()) && c.iter().any(|&v| v != 0.0),
                "{h}: {c:?}"
            );
        }
        let distinct: BTreeSet<String> = chunks.iter().map(|c| format!("{c:?}")).collect();
        assert_eq!(distinct.len(), 12, "{h}: chunks repeat across frames");
    }
}

#[test]
fn a_frame_with_a_nan_is_refused_and_every_head_flags_its_output() {
    let s = Scratch::new("nan");
    let heads =
        "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n\n[heads.sum]\nkind = \"checksum\"\n";
    let text = tiny_pipeline("lossless", 20, 50.0, heads)
        .replace("source = \"synthetic\"", "source = \"model\"")
        .replace(
            "outputs = \"outputs.jsonl\"",
            "outputs = \"outputs.jsonl\"\ninject_nan_every = 5",
        );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(
        out.status.success(),
        "one bad frame must not fail the run: {}",
        describe(&out)
    );
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 40, "every frame answered by both heads");
    for l in &lines {
        let seq = l["seq"].as_u64().unwrap();
        let values = l["values"].as_array().unwrap();
        if seq % 5 == 4 {
            assert_eq!(l["status"], "input_rejected", "{l}");
            assert!(values.iter().all(|v| v.as_f64() == Some(0.0)), "{l}");
        } else {
            assert_eq!(l["status"], "ok", "{l}");
            assert!(
                values
                    .iter()
                    .all(|v| v.as_f64().is_some_and(f64::is_finite)),
                "no NaN reaches an action: {l}"
            );
        }
    }
    let hub: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.run_dir().join("stats/hub.json")).unwrap())
            .unwrap();
    assert_eq!(hub["rejected"], 4, "{hub}");
    let log = std::fs::read_to_string(s.run_dir().join("logs/hub.log")).unwrap();
    assert!(log.contains("latent[0] is NaN"), "{log}");
}

#[test]
fn an_unknown_prompt_refuses_its_frames_and_the_heads_say_so() {
    let s = Scratch::new("prompt");
    // A prompts file that knows another prompt only (tiny: text_dim 16, text_len 5).
    let prompts = s.dir.join("prompts.safetensors");
    checkpoint::weights::save_safetensors(
        &prompts,
        &[("00".repeat(32), vec![5, 16], vec![0.1; 80])],
        false,
        None,
    )
    .unwrap();
    let text = tiny_pipeline(
        "lossless",
        6,
        50.0,
        "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n",
    )
    .replace(
        "source = \"synthetic\"",
        "source = \"model\"\nprompts = \"prompts.safetensors\"",
    );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(
        out.status.success(),
        "refused frames must not fail the run: {}",
        describe(&out)
    );
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 6);
    assert!(
        lines.iter().all(|l| l["status"] == "input_rejected"),
        "{lines:?}"
    );
    let log = std::fs::read_to_string(s.run_dir().join("logs/hub.log")).unwrap();
    assert!(
        log.contains("unknown prompt") && log.contains("prompts.safetensors"),
        "{log}"
    );
}

#[test]
fn rgb8_camera_frames_are_encoded_by_the_hub_vae_and_bad_ones_refused() {
    let s = Scratch::new("rgb8");
    let heads =
        "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n\n[heads.sum]\nkind = \"checksum\"\n";
    // [hub.vae] empty: the tiny preset's VAE; frames become RGB8 64 x 64 (16 x the 4 x 4 grid).
    let text = tiny_pipeline("lossless", 12, 50.0, heads)
        .replace("source = \"synthetic\"", "source = \"model\"")
        .replace("text_len = 5", "text_len = 5\n\n[hub.vae]")
        .replace(
            "outputs = \"outputs.jsonl\"",
            "outputs = \"outputs.jsonl\"\ninject_bad_length_every = 6",
        );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    // 12 frames, 2 of them with a header that lies about the payload: refused, flagged.
    for hop in ["hub.vae", "hub.dit"] {
        assert_eq!(summary["hops"][hop]["count"], 10, "{hop}: {summary}");
    }
    let table = String::from_utf8_lossy(&out.stdout);
    let rows: Vec<&str> = table
        .lines()
        .map(|l| l.split_whitespace().next().unwrap_or(""))
        .collect();
    let at = |name: &str| rows.iter().position(|r| *r == name).unwrap();
    assert!(
        at("hub.compute") + 1 == at("hub.vae") && at("hub.vae") + 1 == at("hub.dit"),
        "{table}"
    );
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 24, "every frame answered by both heads");
    for l in &lines {
        let seq = l["seq"].as_u64().unwrap();
        let expected = if seq % 6 == 5 { "input_rejected" } else { "ok" };
        assert_eq!(l["status"], expected, "{l}");
        if expected == "ok" {
            let v = l["values"].as_array().unwrap();
            assert!(
                v.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)),
                "{l}"
            );
        }
    }
    let log = std::fs::read_to_string(s.run_dir().join("logs/hub.log")).unwrap();
    assert!(
        log.contains("payload bytes") && log.contains("12288"),
        "{log}"
    );
}

#[test]
fn camera_images_from_a_directory_feed_the_hub_and_heatmaps_are_saved() {
    let s = Scratch::new("images");
    // Two cameras side by side: 64 x 128 frames (a 4 x 8 latent grid).
    let cams = s.dir.join("cams");
    for (cam, shade) in [("0_agentview", 40u8), ("1_wrist", 200u8)] {
        std::fs::create_dir_all(cams.join(cam)).unwrap();
        for i in 0..3u8 {
            image::RgbImage::from_fn(96, 80, |x, y| {
                image::Rgb([
                    shade,
                    (x as u8).wrapping_mul(3),
                    (y as u8).wrapping_add(40 * i),
                ])
            })
            .save(cams.join(cam).join(format!("{i:04}.png")))
            .unwrap();
        }
    }
    let heads = "[heads.aff]\nkind = \"affordance\"\npreset = \"tiny\"\n\n[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n";
    let text = tiny_pipeline("lossless", 6, 50.0, heads)
        .replace("latent_size = [1, 4, 4]", "latent_size = [1, 4, 8]")
        .replace("source = \"synthetic\"", "source = \"model\"")
        .replace("text_len = 5", "text_len = 5\n\n[hub.vae]")
        .replace(
            "outputs = \"outputs.jsonl\"",
            "outputs = \"outputs.jsonl\"\nimage_dir = \"cams\"\nheatmaps = \"heatmaps\"",
        );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let log = std::fs::read_to_string(s.run_dir().join("logs/producer.log")).unwrap();
    assert!(
        log.contains("camera frames from image files") && log.contains("frames=3"),
        "{log}"
    );
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 12, "every frame answered by both heads");
    assert!(lines.iter().all(|l| l["status"] == "ok"), "{lines:?}");
    // One heatmap per frame, [h, w] = [2, 4] cells of 16 px.
    let mut maps: Vec<_> = std::fs::read_dir(s.run_dir().join("heatmaps"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    maps.sort();
    assert_eq!(maps.len(), 6, "{maps:?}");
    let img = image::open(&maps[0]).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (64, 32));
    assert!(
        img.pixels().any(|p| p[0] == 255),
        "the hottest cell is white"
    );
}

/// A model head on the synthetic source's cache (an integrity pattern, not a model's K and V)
/// answers every frame `input_rejected` and counts it, unless its table says
/// `accept_synthetic = true`; the checksum head beside it reads the pattern as always.
#[test]
fn a_model_head_refuses_the_synthetic_cache_unless_told_to_accept_it() {
    let s = Scratch::new("synthetic-refused");
    let heads = "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n\n[heads.drill]\nkind = \"action\"\npreset = \"tiny\"\naccept_synthetic = true\n\n[heads.sum]\nkind = \"checksum\"\n";
    let config = s.config(&tiny_pipeline("lossless", 8, 50.0, heads));
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let lines = s.outputs("outputs.jsonl");
    for (head, status) in [("act", "input_rejected"), ("drill", "ok"), ("sum", "ok")] {
        let mine: Vec<_> = lines.iter().filter(|l| l["head"] == head).collect();
        assert_eq!(mine.len(), 8, "{head}");
        assert!(
            mine.iter().all(|l| l["status"] == status),
            "{head}: {mine:?}"
        );
    }
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(s.run_dir().join("stats/head-act.json")).unwrap())
            .unwrap();
    assert_eq!(stats["rejected"], 8, "{stats}");
    let log = std::fs::read_to_string(s.run_dir().join("logs/head-act.log")).unwrap();
    assert!(log.contains("accept_synthetic = true"), "{log}");
}
