//! A bad KV sample never kills a head: a rogue publisher on the KV service (this test, standing
//! in for the hub) sends a good sample, one whose header claims another shape after the head has
//! docked, one whose payload is shorter than its header's layout, one of a dtype code no build
//! knows, and a good one again. The
//! head (a real `head-worker` process) answers every one, the bad ones with `input_rejected`,
//! and is still serving afterwards.

use shm_types::qos::{self, ChannelQos};
use shm_types::{pattern, HeadOutputHeader, KvDtype, KvHeader, OutputStatus, ServiceNames};
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};
use wam_runtime::PipelineConfig;
use wam_tests::{bin_dir, tiny_pipeline, Scratch};

#[test]
fn bad_kv_samples_are_answered_and_the_head_keeps_serving() {
    let s = Scratch::new("rogue-kv");
    let text = tiny_pipeline("lossless", 4, 10.0, "[heads.chk]\nkind = \"checksum\"\n");
    let config = s.config(&text);
    let cfg = PipelineConfig::parse(&text, &config).unwrap();
    let shape = cfg.hub_kv_shape().unwrap();
    let layout = shape.layout();
    let names = ServiceNames::new(&s.ns).unwrap();
    let node = wam_runtime::process::create_node("rogue-hub").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let kv_qos = ChannelQos::new(cfg.pipeline.delivery, 1);
    let kv = qos::open_channel::<f32, KvHeader>(&node, &names.kv(), &kv_qos).unwrap();
    // Room for a sample one value longer than the layout, to send a short one below it.
    let kv_pub = qos::publisher(
        &kv,
        &names.kv(),
        layout.total_len() + 1,
        &kv_qos,
        stop.clone(),
    )
    .unwrap();
    let kv_notifier = qos::notifier(&node, &names.kv()).unwrap();
    let out_name = names.head_out("chk");
    let out_qos = ChannelQos::head_output(cfg.pipeline.delivery);
    let out = qos::open_channel::<f32, HeadOutputHeader>(&node, &out_name, &out_qos).unwrap();
    let out_sub = qos::subscriber(&out, &out_name, &out_qos).unwrap();

    let run_dir = s.run_dir();
    std::fs::create_dir_all(&run_dir).unwrap();
    let mut head = Command::new(bin_dir().join("head-worker"))
        .args(["serve", "--head", "chk", "--config"])
        .arg(&config)
        .args(["--ns", &s.ns, "--run-dir"])
        .arg(&run_dir)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !run_dir.join("ready/head-chk").exists() {
        assert!(Instant::now() < deadline, "the head never became ready");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Until the head's subscriber is connected, a sample could reach nobody.
    std::thread::sleep(Duration::from_millis(300));

    let send = |seq: u64, len: usize, fingerprint_off: bool, dtype_code: u32| {
        let sample = kv_pub.loan_slice_uninit(len).unwrap();
        let values = pattern::frame_values(seq);
        let mut sample = sample.write_from_fn(values);
        let h: &mut KvHeader = sample.user_header_mut();
        h.write_shape(&shape, KvDtype::F32);
        h.dtype = dtype_code;
        h.seq = seq;
        h.kv_seq = seq;
        h.kv_source = 0;
        if fingerprint_off {
            // The shape of another hub: one more layer.
            let mut other = shape;
            other.num_layers += 1;
            h.write_shape(&other, KvDtype::F32);
            h.seq = seq;
            h.kv_seq = seq;
        }
        sample.send().unwrap();
        kv_notifier.notify().unwrap();
    };
    let total = layout.total_len();
    let (f32_code, unknown) = (KvDtype::F32 as u32, 9);
    let plan = [
        (0, total, false, f32_code, OutputStatus::Ok),
        (1, total, true, f32_code, OutputStatus::InputRejected),
        (2, total - 7, false, f32_code, OutputStatus::InputRejected),
        (3, total, false, unknown, OutputStatus::InputRejected),
        (4, total, false, f32_code, OutputStatus::Ok),
    ];
    let mut got = Vec::new();
    for &(seq, len, off, code, _) in &plan {
        send(seq, len, off, code);
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(sample) = out_sub.receive().unwrap() {
                let h = sample.user_header();
                got.push((h.seq, h.status, sample.payload().to_vec()));
                break;
            }
            assert!(Instant::now() < deadline, "no answer to KV sample {seq}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let still_running = head.try_wait().unwrap().is_none();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(head.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let output = head.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&output.stderr);
    assert!(still_running, "the head exited on a bad sample: {log}");
    for ((seq, status, values), (want_seq, _, _, _, want)) in got.iter().zip(&plan) {
        assert_eq!(*seq, *want_seq);
        assert_eq!(*status, *want as u32, "sample {seq}: {log}");
        if *want == OutputStatus::Ok {
            // [ok, bad values, first bad index]: the pattern checked in place.
            assert_eq!(values, &vec![1.0, 0.0, -1.0], "sample {seq}");
        }
    }
    assert!(log.contains("KV sample refused (1 so far)"), "{log}");
    assert!(log.contains("KV sample refused (2 so far)"), "{log}");
    assert!(log.contains("KV dtype code 9 is unknown"), "{log}");
}
