//! Fault tolerance across real processes: supervised restarts of a head and of the hub, a head
//! stopped and started on request, slow consumers in both delivery modes, and a frame whose
//! header disagrees with its payload. Each test runs its own pipeline in its own namespace.

use std::process::{Child, Output};
use std::time::{Duration, Instant};
use wam_tests::{bin_dir, describe, kill9, tiny_pipeline, Scratch};

const TWO_HEADS: &str = "[heads.a]\nkind = \"checksum\"\n\n[heads.b]\nkind = \"checksum\"\n";

fn finish(child: Child) -> Output {
    let mut child = child;
    let deadline = Instant::now() + Duration::from_secs(90);
    while child.try_wait().expect("wait for wamctl").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("wamctl did not finish within 90 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("wamctl output")
}

fn stats(s: &Scratch, stem: &str) -> serde_json::Value {
    let p = s.run_dir().join("stats").join(format!("{stem}.json"));
    let text =
        std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()));
    serde_json::from_str(&text).expect("stats parse")
}

fn log(s: &Scratch, process: &str) -> String {
    std::fs::read_to_string(s.run_dir().join("logs").join(format!("{process}.log")))
        .unwrap_or_default()
}

#[test]
fn a_killed_head_is_restarted_and_serves_again_while_the_other_loses_nothing() {
    let s = Scratch::new("restart-head");
    let heads = TWO_HEADS.replace(
        "[heads.b]\nkind = \"checksum\"\n",
        "[heads.b]\nkind = \"checksum\"\nrestart = \"on-failure\"\nmax_restarts = 2\nrestart_backoff_s = 0.1\n",
    );
    let config = s.config(&tiny_pipeline("lossless", 400, 100.0, &heads));
    let child = s.spawn_wamctl_run(&config, &[]);
    s.wait_ready("producer");
    std::thread::sleep(Duration::from_millis(800));
    kill9(s.wait_ready("head-b"));
    let out = finish(child);
    assert!(
        out.status.success(),
        "a restarted head is not a failure: {}",
        describe(&out)
    );
    let summary = s.summary();
    // The surviving head lost nothing and the hub kept serving.
    assert_eq!(summary["heads"]["a"]["received"], 400, "{summary}");
    assert_eq!(summary["heads"]["a"]["missed"], 0, "{summary}");
    // Head b came back by itself, re-docked, and served the rest of the run.
    let b = &summary["heads"]["b"];
    assert_eq!(b["restarts"], 1, "{summary}");
    let second = stats(&s, "head-b.1");
    assert!(
        second["published"].as_u64().unwrap() > 50,
        "the restarted head serves again: {second}"
    );
    let missed = b["missed"].as_u64().unwrap();
    assert!(missed > 0 && missed < 400, "{summary}");
    let answered = summary["hops"]["e2e[b]"]["count"].as_u64().unwrap();
    assert_eq!(
        answered + missed,
        400,
        "every frame b missed is counted: {summary}"
    );
    // The killed start's last second of counters is lost: b's own figures are lower bounds, and
    // the report says so; the producer's count of b's outputs is exact. At 100 Hz a second is
    // at most 100 outputs.
    assert_eq!(b["lower_bound"], true, "{summary}");
    let published = b["published"].as_u64().unwrap();
    assert!(
        published <= answered && answered - published <= 110,
        "b says it published {published}, the producer got {answered}: {summary}"
    );
    assert_eq!(summary["heads"]["a"]["lower_bound"], false, "{summary}");
    assert_eq!(summary["heads"]["a"]["published"], 400, "{summary}");
    let events = summary["events"].as_array().unwrap();
    assert_eq!(events.len(), 1, "{summary}");
    assert_eq!(events[0]["process"], "head-b");
    assert_eq!(events[0]["action"], "restarted");
    assert!(
        events[0]["reason"]
            .as_str()
            .unwrap()
            .contains("killed by SIGKILL"),
        "{summary}"
    );
    assert!(events[0]["back_after_s"].as_f64().is_some(), "{summary}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("published at least"), "{stdout}");
    assert!(
        stdout.contains("head-b restarted") && stdout.contains("serving again after"),
        "{stdout}"
    );
}

#[test]
fn a_head_past_its_restart_limit_is_a_failure() {
    let s = Scratch::new("give-up");
    let heads = TWO_HEADS.replace(
        "[heads.b]\nkind = \"checksum\"\n",
        "[heads.b]\nkind = \"checksum\"\nrestart = \"on-failure\"\nmax_restarts = 1\nrestart_backoff_s = 0.05\n",
    );
    let config = s.config(&tiny_pipeline("lossless", 300, 100.0, &heads));
    let child = s.spawn_wamctl_run(&config, &[]);
    s.wait_ready("producer");
    std::thread::sleep(Duration::from_millis(300));
    let first = s.wait_ready("head-b");
    kill9(first);
    // Wait for the restarted instance, then kill it too.
    let deadline = Instant::now() + Duration::from_secs(20);
    let second = loop {
        let pid = s.wait_ready("head-b");
        if pid != first {
            break pid;
        }
        assert!(Instant::now() < deadline, "head-b was not restarted");
        std::thread::sleep(Duration::from_millis(10));
    };
    kill9(second);
    let out = finish(child);
    assert!(!out.status.success(), "{}", describe(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(&format!(
            "head-b (head-worker, pid {second}) was killed by SIGKILL"
        )) && stderr.contains("gave up after 1 restarts"),
        "{}",
        describe(&out)
    );
    let summary = s.summary();
    assert_eq!(summary["heads"]["a"]["received"], 300, "{summary}");
}

#[test]
fn a_killed_hub_is_restarted_and_the_heads_wait_quietly_and_pick_it_up() {
    let s = Scratch::new("restart-hub");
    // The backoff keeps the hub down for more than the heads' 2 s silence threshold.
    let text = tiny_pipeline("lossless", 500, 100.0, TWO_HEADS).replace(
        "text_len = 5",
        "text_len = 5\nrestart = \"on-failure\"\nrestart_backoff_s = 2.5",
    );
    let config = s.config(&text);
    let child = s.spawn_wamctl_run(&config, &[]);
    s.wait_ready("producer");
    std::thread::sleep(Duration::from_millis(500));
    let heads_before = (s.wait_ready("head-a"), s.wait_ready("head-b"));
    kill9(s.wait_ready("hub"));
    let out = finish(child);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["restarts"]["hub"], 1, "{summary}");
    for h in ["a", "b"] {
        let head = &summary["heads"][h];
        // Nobody else was restarted; both heads got KV from the new hub.
        assert_eq!(head["restarts"], 0, "{summary}");
        let missed = head["missed"].as_u64().unwrap();
        assert!(
            missed > 100 && missed < 500,
            "the outage shows as missed frames: {summary}"
        );
        let l = log(&s, &format!("head-{h}"));
        assert_eq!(
            l.matches("no KV from the hub").count(),
            1,
            "one quiet line while the hub is down:\n{l}"
        );
        assert!(l.contains("KV flowing again"), "{l}");
        assert!(!l.contains("ERROR"), "no error storm:\n{l}");
        assert!(l.lines().count() < 20, "no log storm:\n{l}");
    }
    assert!(!s.run_dir().join("stats/head-a.1.json").exists());
    assert_eq!(
        heads_before,
        (s.wait_ready("head-a"), s.wait_ready("head-b")),
        "the heads kept their processes"
    );
    let hub_again = stats(&s, "hub.1");
    assert!(
        hub_again["published"].as_u64().unwrap() > 100,
        "{hub_again}"
    );
    // The producer reported the outage.
    let producer = log(&s, "producer");
    assert!(producer.contains("hub outage"), "{producer}");
    let undelivered = stats(&s, "producer")["drops"]["frame.transport"]
        .as_u64()
        .unwrap_or(0);
    assert!(undelivered > 100, "frames published while no hub was up");
}

#[test]
fn a_head_stopped_on_request_starts_again_and_re_docks() {
    let s = Scratch::new("stop-start");
    let config = s.config(&tiny_pipeline("lossless", 600, 100.0, TWO_HEADS));
    let child = s.spawn_wamctl_run(&config, &[]);
    s.wait_ready("producer");
    std::thread::sleep(Duration::from_millis(500));
    let wamctl = |op: &str| {
        std::process::Command::new(bin_dir().join("wamctl"))
            .args(["head", op, "b", "--run-dir"])
            .arg(s.run_dir())
            .output()
            .expect("wamctl head")
    };
    let out = wamctl("stop");
    assert!(out.status.success(), "{}", describe(&out));
    std::thread::sleep(Duration::from_millis(800));
    let again = wamctl("stop");
    assert!(
        !again.status.success(),
        "stopping a stopped head is refused"
    );
    assert!(
        String::from_utf8_lossy(&again.stdout).contains("not running"),
        "{}",
        describe(&again)
    );
    let out = wamctl("start");
    assert!(out.status.success(), "{}", describe(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("docked and serving"));
    let out = finish(child);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    assert_eq!(summary["heads"]["a"]["received"], 600, "{summary}");
    let b = &summary["heads"]["b"];
    assert_eq!(b["restarts"], 0, "a requested stop is not a restart");
    let missed = b["missed"].as_u64().unwrap();
    assert!(missed > 20 && missed < 600, "{summary}");
    assert!(stats(&s, "head-b.1")["published"].as_u64().unwrap() > 50);
    let actions: Vec<&str> = summary["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    assert_eq!(actions, ["stopped_on_request", "started_on_request"]);
    // Unknown heads are refused by name; after the run no supervisor answers.
    let out = std::process::Command::new(bin_dir().join("wamctl"))
        .args(["head", "stop", "b", "--run-dir"])
        .arg(s.run_dir())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no `wamctl run` is serving"),
        "{}",
        describe(&out)
    );
}

#[test]
fn a_slow_head_drops_frames_in_latest_mode_without_slowing_the_others() {
    let s = Scratch::new("slow-latest");
    let heads = TWO_HEADS.replace(
        "[heads.b]\nkind = \"checksum\"\n",
        "[heads.b]\nkind = \"checksum\"\ntest_delay_ms = 40\n",
    );
    let config = s.config(&tiny_pipeline("latest", 200, 100.0, &heads));
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    // In latest mode a busy machine may skip a frame anywhere; the slow head must not make the
    // hub or the fast head skip more than that.
    let hub = summary["hops"]["hub.compute"]["count"].as_u64().unwrap();
    let a = summary["heads"]["a"]["received"].as_u64().unwrap();
    assert!(hub >= 120 && a >= 120, "{summary}");
    let b = &summary["heads"]["b"];
    let (received, drops) = (
        b["received"].as_u64().unwrap(),
        b["drops"].as_u64().unwrap(),
    );
    assert!(
        received < 120 && received < a / 2,
        "a 40 ms head cannot take 100 Hz: {summary}"
    );
    assert!(drops > 50, "its skipped frames are drops: {summary}");
    // The fast head's latency does not carry the slow head's delay.
    assert!(
        summary["hops"]["e2e[a]"]["p50_us"].as_f64().unwrap() < 40_000.0,
        "{summary}"
    );
}

#[test]
fn a_slow_head_throttles_the_pipeline_in_lossless_mode() {
    let s = Scratch::new("slow-lossless");
    let heads = TWO_HEADS.replace(
        "[heads.b]\nkind = \"checksum\"\n",
        "[heads.b]\nkind = \"checksum\"\ntest_delay_ms = 20\n",
    );
    let config = s.config(&tiny_pipeline("lossless", 60, 1000.0, &heads));
    let t = Instant::now();
    let out = s.wamctl_run(&config, &[]);
    let elapsed = t.elapsed();
    assert!(out.status.success(), "{}", describe(&out));
    let summary = s.summary();
    for h in ["a", "b"] {
        assert_eq!(summary["heads"][h]["received"], 60, "{summary}");
        assert_eq!(summary["heads"][h]["missed"], 0, "{summary}");
    }
    // 60 frames through a 20 ms head take at least 1.2 s, although they were due within 60 ms.
    assert!(elapsed >= Duration::from_millis(1200), "{elapsed:?}");
    assert!(
        summary["hops"]["e2e[a]"]["max_us"].as_f64().unwrap() > 200_000.0,
        "the backlog shows in every head's e2e: {summary}"
    );
}

#[test]
fn a_frame_whose_header_disagrees_with_its_payload_is_refused_and_flagged() {
    let s = Scratch::new("bad-length");
    let text = tiny_pipeline("lossless", 20, 100.0, TWO_HEADS).replace(
        "outputs = \"outputs.jsonl\"",
        "outputs = \"outputs.jsonl\"\ninject_bad_length_every = 4",
    );
    let config = s.config(&text);
    let out = s.wamctl_run(&config, &[]);
    assert!(out.status.success(), "{}", describe(&out));
    let lines = s.outputs("outputs.jsonl");
    assert_eq!(lines.len(), 40, "every frame answered by both heads");
    for l in &lines {
        let seq = l["seq"].as_u64().unwrap();
        let expected = if seq % 4 == 3 { "input_rejected" } else { "ok" };
        assert_eq!(l["status"], expected, "{l}");
    }
    assert_eq!(stats(&s, "hub")["rejected"], 5);
    let hub = log(&s, "hub");
    assert!(
        hub.contains("payload bytes") && hub.contains("frame 3"),
        "the error names the frame and the lengths:\n{hub}"
    );
}
