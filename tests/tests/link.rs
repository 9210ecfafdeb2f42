//! A pipeline across hosts on one machine: two iceoryx2 domains (two prefixes, so nothing is
//! shared through /dev/shm), bridged by iceoryx2's link over Zenoh on 127.0.0.1. Host "gpu" runs
//! the producer and the hub, host "robot" the heads; each host is its own `wamctl run --host`.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};
use wam_tests::{bin_dir, describe, tiny_pipeline, Scratch};

/// A TCP port nobody listens on now (the kernel's pick; free again once the probe closes).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port on 127.0.0.1")
}

/// The two hosts' iceoryx2 domains of one test, removed from /dev/shm and iceoryx2's directory
/// when it ends.
struct Domains {
    gpu: String,
    robot: String,
}

impl Domains {
    fn new(tag: &str) -> Self {
        let id = format!("wt{}{tag}", std::process::id());
        Self {
            gpu: format!("{id}g_"),
            robot: format!("{id}r_"),
        }
    }
}

impl Drop for Domains {
    fn drop(&mut self) {
        wam_tests::remove_iox2_domains(&[self.gpu.as_str(), self.robot.as_str()]);
    }
}

fn pipeline(delivery: &str, frames: u64, rate_hz: f64, d: &Domains, port: u16) -> String {
    pipeline_docking(delivery, frames, rate_hz, d, port, "head")
}

/// The action head docking at `dock_at` ("head": in its process on the whole cache; "hub": in
/// a dock process on the gpu host, only its docked view crossing).
fn pipeline_docking(
    delivery: &str,
    frames: u64,
    rate_hz: f64,
    d: &Domains,
    port: u16,
    dock_at: &str,
) -> String {
    let heads = format!(
        "[heads.act]\nkind = \"action\"\npreset = \"tiny\"\naccept_synthetic = true\nhost = \"robot\"\ndock_at = \"{dock_at}\"\n\
         [heads.integrity]\nkind = \"checksum\"\nhost = \"robot\"\n"
    );
    let text = tiny_pipeline(delivery, frames, rate_hz, &heads)
        .replace("text_len = 5", "text_len = 5\nhost = \"gpu\"");
    format!(
        "{text}\n[pipeline.link]\npeer_timeout_s = 2.0\n\
         [pipeline.link.hosts.gpu]\nlisten = [\"tcp/127.0.0.1:{port}\"]\ndomain = \"{}\"\n\
         [pipeline.link.hosts.robot]\nconnect = [\"tcp/127.0.0.1:{port}\"]\ndomain = \"{}\"\n",
        d.gpu, d.robot
    )
}

fn start(s: &Scratch, config: &Path, host: &str) -> Child {
    Command::new(bin_dir().join("wamctl"))
        .arg("run")
        .arg(config)
        .args(["--host", host, "--ns", &s.ns, "--run-dir"])
        .arg(s.dir.join(host))
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start wamctl run")
}

fn summary(s: &Scratch, host: &str) -> serde_json::Value {
    let p = s.dir.join(host).join("summary.json");
    let text =
        std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()));
    serde_json::from_str(&text).expect("summary.json parses")
}

fn wait(child: Child, what: &str) -> Output {
    let out = child.wait_with_output().expect("wait for wamctl");
    assert!(out.status.success(), "{what}: {}", describe(&out));
    out
}

/// Both hosts run to the end: the robot first (the gpu host's first frame waits for it; the
/// other order works too). Returns (gpu, robot).
fn run_hosts(s: &Scratch, config: &Path) -> (Output, Output) {
    let robot = start(s, config, "robot");
    let gpu = start(s, config, "gpu");
    let gpu_out = wait(gpu, "gpu");
    (gpu_out, wait(robot, "robot"))
}

/// Every output line of `head` the gpu host's producer wrote, in order.
fn output_lines(s: &Scratch, head: &str) -> Vec<serde_json::Value> {
    let p = s.dir.join("gpu").join("outputs.jsonl");
    std::fs::read_to_string(&p)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("outputs line parses"))
        .filter(|v| v["head"] == head)
        .collect()
}

/// The frame of each output of `head`, in order.
fn outputs_of(s: &Scratch, head: &str) -> Vec<u64> {
    output_lines(s, head)
        .iter()
        .map(|v| v["seq"].as_u64().expect("seq"))
        .collect()
}

/// Lossless across the link: both heads on the other host answer every frame, the report of
/// each host holds its own hops (the robot's no hub hop, the gpu's `link.transport` per head).
#[test]
fn heads_on_another_host_answer_every_frame_over_the_link() {
    const FRAMES: u64 = 30;
    let s = Scratch::new("link-all");
    let d = Domains::new("a");
    let config = s.config(&pipeline("lossless", FRAMES, 20.0, &d, free_port()));
    let (gpu_out, robot_out) = run_hosts(&s, &config);
    let g = summary(&s, "gpu");
    let r = summary(&s, "robot");
    for head in ["act", "integrity"] {
        let seqs = outputs_of(&s, head);
        assert_eq!(
            seqs,
            (0..FRAMES).collect::<Vec<_>>(),
            "{head}: every frame answered once, in order\n{}",
            describe(&gpu_out)
        );
        assert_eq!(g["heads"][head]["missed"], 0, "{g}");
        assert_eq!(g["heads"][head]["host"], "robot", "{g}");
        assert_eq!(
            g["hops"][format!("link.transport[{head}]")]["count"],
            FRAMES
        );
        assert_eq!(g["hops"][format!("e2e[{head}]")]["count"], FRAMES);
        // Stamps of the other host's clock are not turned into one-way hops.
        assert!(
            g["hops"].get(format!("kv.transport[{head}]")).is_none(),
            "{g}"
        );
        assert!(
            g["hops"].get(format!("output.transport[{head}]")).is_none(),
            "{g}"
        );
        assert_eq!(
            r["heads"][head]["received"],
            FRAMES,
            "{r}\n{}",
            describe(&robot_out)
        );
        assert_eq!(r["heads"][head]["published"], FRAMES, "{r}");
        assert_eq!(r["hops"][format!("head.compute[{head}]")]["count"], FRAMES);
    }
    assert!(r["hops"].get("hub.compute").is_none(), "{r}");
    assert!(g["hops"]["hub.compute"]["count"] == FRAMES, "{g}");
    let robot_log = String::from_utf8_lossy(&robot_out.stdout);
    assert!(
        robot_log.contains("serving until the producer's host gpu"),
        "{robot_log}"
    );
}

/// A head that docks at the hub: its dock process runs on the gpu host, only its docked view
/// crosses to the robot (the integrity head still reads the whole cache over the link), and its
/// outputs are those of the same head docking the whole cache itself on the robot.
#[test]
fn a_head_docked_at_the_hub_gets_its_docked_view_over_the_link() {
    const FRAMES: u64 = 20;
    let mut outputs = Vec::new();
    for dock_at in ["hub", "head"] {
        let s = Scratch::new(&format!("link-dock-{dock_at}"));
        let d = Domains::new(&format!("d{dock_at}"));
        let config = s.config(&pipeline_docking(
            "lossless",
            FRAMES,
            20.0,
            &d,
            free_port(),
            dock_at,
        ));
        let (gpu_out, robot_out) = run_hosts(&s, &config);
        let g = summary(&s, "gpu");
        let r = summary(&s, "robot");
        assert_eq!(
            outputs_of(&s, "act"),
            (0..FRAMES).collect::<Vec<_>>(),
            "{}",
            describe(&gpu_out)
        );
        if dock_at == "hub" {
            assert_eq!(g["hops"]["dock.compute[act]"]["count"], FRAMES, "{g}");
            assert_eq!(
                r["heads"]["act"]["received"],
                FRAMES,
                "{r}\n{}",
                describe(&robot_out)
            );
            assert!(g["hops"].get("head.compute[act]").is_none(), "{g}");
        }
        let values: Vec<serde_json::Value> = output_lines(&s, "act")
            .into_iter()
            .map(|v| v["values"].clone())
            .collect();
        outputs.push(values);
    }
    assert_eq!(
        outputs[0], outputs[1],
        "docking at the hub changed the outputs"
    );
}

/// The link process of the heads' host is killed mid-run: the supervisor starts it again, it
/// reconnects, and the heads answer the frames published after it is back.
#[test]
fn a_killed_link_is_restarted_and_the_heads_resume() {
    const FRAMES: u64 = 80;
    let s = Scratch::new("link-kill");
    let d = Domains::new("k");
    let config = s.config(&pipeline("lossless", FRAMES, 20.0, &d, free_port()));
    let robot = start(&s, &config, "robot");
    let gpu = start(&s, &config, "gpu");
    let link_ready = s.dir.join("robot/ready/link");
    let producer_ready = s.dir.join("gpu/ready/producer");
    let deadline = Instant::now() + Duration::from_secs(60);
    while !producer_ready.exists() {
        assert!(
            Instant::now() < deadline,
            "the gpu host's producer never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(1000));
    let pid: i32 = std::fs::read_to_string(&link_ready)
        .expect("the robot's link is ready")
        .trim()
        .parse()
        .expect("a pid");
    let killed_at = Instant::now();
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), nix::sys::signal::SIGKILL)
        .expect("kill the robot's link");
    let gpu_out = wait(gpu, "gpu");
    let robot_out = wait(robot, "robot");
    let ran = killed_at.elapsed();
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(s.dir.join("robot/run.json")).expect("robot run.json"),
    )
    .expect("run.json parses");
    let restarted = meta["events"]
        .as_array()
        .expect("events")
        .iter()
        .find(|e| e["process"] == "link" && e["action"] == "restarted")
        .unwrap_or_else(|| panic!("no restart of the link: {meta}\n{}", describe(&robot_out)));
    let back = restarted["back_after_s"]
        .as_f64()
        .unwrap_or_else(|| panic!("the link never came back: {restarted}"));
    assert!(back < ran.as_secs_f64(), "{restarted}");
    for head in ["act", "integrity"] {
        let seqs = outputs_of(&s, head);
        // The last frame was published after the link was back, and it was answered.
        assert_eq!(
            seqs.last().copied(),
            Some(FRAMES - 1),
            "{head}: {seqs:?}\n{}\n{}",
            describe(&gpu_out),
            describe(&robot_out)
        );
    }
}

/// The shipped `configs/link-loopback.toml` runs as its comment says (both hosts on this
/// machine, the demo hub on "gpu", both heads on "robot").
#[test]
fn the_shipped_loopback_config_runs_across_two_domains() {
    const FRAMES: u64 = 8;
    let s = Scratch::new("link-shipped");
    let _domains = Domains {
        gpu: "wam_gpu_".into(),
        robot: "wam_robot_".into(),
    };
    let config = wam_tests::repo_root().join("configs/link-loopback.toml");
    let frames = FRAMES.to_string();
    let start_host = |host: &str| {
        Command::new(bin_dir().join("wamctl"))
            .arg("run")
            .arg(&config)
            .args([
                "--host",
                host,
                "--frames",
                &frames,
                "--ns",
                &s.ns,
                "--run-dir",
            ])
            .arg(s.dir.join(host))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start wamctl run")
    };
    let robot = start_host("robot");
    let gpu = start_host("gpu");
    let gpu_out = wait(gpu, "gpu");
    wait(robot, "robot");
    let g = summary(&s, "gpu");
    for head in ["action", "integrity"] {
        assert_eq!(g["heads"][head]["missed"], 0, "{g}\n{}", describe(&gpu_out));
        assert_eq!(g["hops"][format!("e2e[{head}]")]["count"], FRAMES, "{g}");
    }
}
