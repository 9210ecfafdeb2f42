//! `wamctl bench link`: a pipeline across two hosts on this machine (two iceoryx2 domains,
//! iceoryx2's link over Zenoh on 127.0.0.1) at the paper shape, twice side by side: the action
//! head docking the whole cache on the other host, and docking at the hub (only its docked view
//! crosses). Per layout: the bytes per frame the loopback interface carried (`/proc/net/dev`,
//! both directions, Zenoh's and TCP's framing included), the link hop `link.transport[action]`
//! p50/p99 and the frames per second a 10 GbE and a 1 GbE link would carry at those bytes.
//!
//! The hub publishes the synthetic source at the paper shape (30 layers × 98 tokens × 3072, bf16
//! by default): what is measured is the transport, not the hub's compute.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const FRAMES: u64 = 20;
const RATE_HZ: f64 = 1.0;

/// Bytes the loopback interface has received so far (`lo` in /proc/net/dev).
fn loopback_bytes() -> Result<u64> {
    let text = std::fs::read_to_string("/proc/net/dev").context("cannot read /proc/net/dev")?;
    text.lines()
        .find_map(|l| {
            let (name, rest) = l.split_once(':')?;
            (name.trim() == "lo")
                .then(|| rest.split_whitespace().next()?.parse::<u64>().ok())
                .flatten()
        })
        .context("no `lo` interface in /proc/net/dev")
}

fn config(dock_at: &str, port: u16, tag: &str) -> String {
    format!(
        r#"[pipeline]
frames = {FRAMES}
rate_hz = {RATE_HZ}
delivery = "lossless"
ready_timeout_s = 300.0
drain_timeout_s = 30.0

[pipeline.link]
peer_timeout_s = 3.0
[pipeline.link.hosts.gpu]
listen = ["tcp/127.0.0.1:{port}"]
domain = "wbl{tag}g_"
[pipeline.link.hosts.robot]
connect = ["tcp/127.0.0.1:{port}"]
domain = "wbl{tag}r_"

[frames]
latent_size = [1, 14, 28]

[hub]
host = "gpu"
source = "synthetic"
preset = "paper"

[heads.action]
host = "robot"
kind = "action"
preset = "paper"
accept_synthetic = true
dock_at = "{dock_at}"
"#
    )
}

struct Layout {
    dock_at: &'static str,
    bytes_per_frame: f64,
    p50_us: f64,
    p99_us: f64,
    frames: u64,
}

fn run_layout(dir: &Path, dock_at: &'static str, tag: &str) -> Result<Layout> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let path = dir.join(format!("link-{dock_at}.toml"));
    std::fs::write(&path, config(dock_at, port, tag))?;
    let wamctl = std::env::current_exe()?;
    let ns = format!("wam-bench-link-{}-{dock_at}", std::process::id());
    let start = |host: &str| {
        Command::new(&wamctl)
            .arg("run")
            .arg(&path)
            .args(["--host", host, "--ns", &ns, "--run-dir"])
            .arg(dir.join(format!("{dock_at}-{host}")))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
    };
    let before = loopback_bytes()?;
    let robot = start("robot")?;
    let gpu = start("gpu")?;
    let gpu = gpu.wait_with_output()?;
    let robot = robot.wait_with_output()?;
    let after = loopback_bytes()?;
    if !gpu.status.success() || !robot.status.success() {
        bail!(
            "the {dock_at} layout failed (gpu {:?}, robot {:?}); logs under {}",
            gpu.status,
            robot.status,
            dir.display()
        );
    }
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join(format!("{dock_at}-gpu/summary.json")))
            .context("the gpu host wrote no summary.json")?,
    )?;
    let hop = &summary["hops"]["link.transport[action]"];
    let frames = hop["count"].as_u64().unwrap_or(0);
    for prefix in [format!("wbl{tag}g_"), format!("wbl{tag}r_")] {
        for e in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    Ok(Layout {
        dock_at,
        // Everything the run moved over loopback, the warm-up of the sessions included.
        bytes_per_frame: (after - before) as f64 / FRAMES as f64,
        p50_us: hop["p50_us"].as_f64().unwrap_or(0.0),
        p99_us: hop["p99_us"].as_f64().unwrap_or(0.0),
        frames,
    })
}

pub fn run(out: &Path) -> Result<()> {
    let dir = out.with_extension("runs");
    std::fs::create_dir_all(&dir)?;
    println!(
        "bench link: the paper-shape synthetic cache to the paper action head on another host (loopback, {FRAMES} frames at {RATE_HZ} Hz each)"
    );
    let tag = format!("{:x}", std::process::id() % 0xffff);
    let layouts = [
        run_layout(&dir, "head", &tag)?,
        run_layout(&dir, "hub", &tag)?,
    ];
    println!(
        "{:<28} {:>8} {:>14} {:>12} {:>12} {:>12} {:>12}",
        "layout", "frames", "MB per frame", "p50 ms", "p99 ms", "10GbE fps", "1GbE fps"
    );
    let mut rows = Vec::new();
    for l in &layouts {
        let fps = |bits_per_s: f64| bits_per_s / 8.0 / l.bytes_per_frame;
        let what = if l.dock_at == "hub" {
            "docked at the hub"
        } else {
            "whole cache"
        };
        println!(
            "{:<28} {:>8} {:>14.2} {:>12.2} {:>12.2} {:>12.1} {:>12.1}",
            what,
            l.frames,
            l.bytes_per_frame / 1e6,
            l.p50_us / 1e3,
            l.p99_us / 1e3,
            fps(10e9),
            fps(1e9)
        );
        rows.push(serde_json::json!({
            "dock_at": l.dock_at, "frames": l.frames, "bytes_per_frame": l.bytes_per_frame,
            "link_transport_p50_us": l.p50_us, "link_transport_p99_us": l.p99_us,
            "frames_per_s_10gbe": fps(10e9), "frames_per_s_1gbe": fps(1e9),
        }));
    }
    let ratio = layouts[1].bytes_per_frame / layouts[0].bytes_per_frame;
    println!("docked at the hub / whole cache: {ratio:.3} of the bytes");
    super::harness::write_json(
        &PathBuf::from(out),
        serde_json::json!({"suite": "link", "frames": FRAMES, "rate_hz": RATE_HZ, "layouts": rows, "bytes_ratio": ratio}),
    )
}
