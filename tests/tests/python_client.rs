//! The Python client (`clients/python`) against the real pipeline: its ctypes headers match
//! shm-types, it takes the producer's place (`[producer] external = true`) and receives every
//! output, and it may start before the pipeline. Needs Python with the package installed:
//! `WAM_PYTHON`, else `.venv/bin/python` at the repository root, which these tests create where
//! it is missing (`python3 -m venv .venv && .venv/bin/pip install -e clients/python`, as
//! `.ci/run` does; that needs Python 3.9+ with venv, and PyPI for iceoryx2, numpy and Pillow).

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;
use wam_tests::{bin_dir, client_script, describe, python, repo_root, Scratch};

const PIPELINE: &str = r#"
[pipeline]
frames = 20
rate_hz = 50.0
delivery = "lossless"
drain_timeout_s = 3.0
ready_timeout_s = 30.0

[frames]
latent_size = [1, 4, 4]

[producer]
external = true

[hub]
source = "model"
preset = "tiny"
text_len = 5

[heads.act]
kind = "action"
preset = "tiny"

[heads.sum]
kind = "checksum"
"#;

fn drive(s: &Scratch) -> Command {
    let mut c = Command::new(python());
    c.arg(client_script("drive_pipeline.py"))
        .args([&s.ns, "20", "act", "sum"])
        .env("WAM_LATENT", "4,1,4,4")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

/// Starts `wamctl run config`, runs `client` to its end meanwhile, and returns both outputs.
fn run_beside_pipeline(s: &Scratch, config: &Path, client: &mut Command) -> (Output, Output) {
    let wamctl = s.spawn_wamctl_run(config, &[]);
    let client = client.output().expect("run the client");
    if !client.status.success() {
        // A failed client sends no more frames: stop the pipeline rather than wait for them.
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(wamctl.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
    }
    (wamctl.wait_with_output().expect("wamctl output"), client)
}

fn check_run(s: &Scratch, wamctl: Output, client: Output) {
    assert!(client.status.success(), "client: {}", describe(&client));
    let said = String::from_utf8_lossy(&client.stdout);
    assert!(
        said.contains("head act: received 20 outputs of shape (4, 3)"),
        "{said}"
    );
    assert!(said.contains("head sum: received 20 outputs"), "{said}");
    assert!(wamctl.status.success(), "wamctl: {}", describe(&wamctl));
    // The latency report stays whole with an external producer.
    let summary = s.summary();
    assert_eq!(summary["frames"], 20, "{summary}");
    for hop in [
        "frame.transport",
        "hub.compute",
        "kv.transport[act]",
        "head.compute[act]",
        "output.transport[act]",
        "e2e[act]",
        "e2e[sum]",
    ] {
        assert_eq!(summary["hops"][hop]["count"], 20, "{hop}: {summary}");
    }
    assert_eq!(summary["heads"]["act"]["missed"], 0, "{summary}");
}

#[test]
fn python_headers_match_shm_types() {
    let out = Command::new(python())
        .arg(client_script("check_abi.py"))
        .arg(bin_dir().join("wamctl"))
        .output()
        .expect("run python");
    assert!(out.status.success(), "{}", describe(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("ABI matches: 3 headers"));
}

/// `wam_client.embodiments` against the authors' LIBERO and RoboTwin evaluation as the script
/// re-derives it (`check_embodiments.py`): the composed frames, the states, the executed actions,
/// and a `WamClientError` for every bad input. Needs no pipeline.
#[test]
fn python_embodiments_match_the_authors_evaluation() {
    let out = Command::new(python())
        .arg(client_script("check_embodiments.py"))
        .output()
        .expect("run python");
    assert!(out.status.success(), "{}", describe(&out));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("embodiments match the authors' evaluation"),
        "{}",
        describe(&out)
    );
}

#[test]
fn a_python_client_drives_the_tiny_pipeline_and_gets_every_action_chunk() {
    let s = Scratch::new("py");
    let config = s.config(PIPELINE);
    let (wamctl, client) = run_beside_pipeline(&s, &config, &mut drive(&s));
    check_run(&s, wamctl, client);
}

#[test]
fn a_python_client_sends_camera_frames_to_a_hub_with_a_vae() {
    let s = Scratch::new("py-rgb");
    let config = s.config(&PIPELINE.replace("text_len = 5", "text_len = 5\n\n[hub.vae]"));
    let (wamctl, client) = run_beside_pipeline(&s, &config, drive(&s).env("WAM_IMAGES", "64,64"));
    check_run(&s, wamctl, client);
    assert_eq!(s.summary()["hops"]["hub.vae"]["count"], 20);
}

#[test]
fn a_python_client_started_before_the_pipeline_waits_and_connects() {
    let s = Scratch::new("py-early");
    let config = s.config(PIPELINE);
    let client = drive(&s).spawn().expect("start the client");
    std::thread::sleep(Duration::from_millis(1500));
    let wamctl = s.wamctl_run(&config, &[]);
    let client = client.wait_with_output().expect("client output");
    let said = String::from_utf8_lossy(&client.stdout).to_string();
    let waited: f64 = said
        .lines()
        .find_map(|l| l.strip_prefix("connected after "))
        .and_then(|l| l.trim_end_matches(" s").parse().ok())
        .unwrap_or_else(|| panic!("{}", describe(&client)));
    assert!(waited >= 1.0, "the client waited for the pipeline: {said}");
    check_run(&s, wamctl, client);
}

/// A pipeline in an iceoryx2 domain of its own (`WAM_IOX2_DOMAIN`, as `wamctl run --host` sets
/// it): the client given that domain (`WamClient(..., domain=...)`) finds it and gets every
/// output; in iceoryx2's default domain it would see no pipeline at all.
#[test]
fn a_python_client_in_the_pipelines_domain_drives_it() {
    let s = Scratch::new("py-domain");
    let domain = format!("wt{}py_", std::process::id());
    struct Cleanup<'a>(&'a str);
    impl Drop for Cleanup<'_> {
        fn drop(&mut self) {
            wam_tests::remove_iox2_domains(&[self.0]);
        }
    }
    let _cleanup = Cleanup(&domain);
    let config = s.config(PIPELINE);
    let wamctl = s
        .wamctl_command(&config, &[])
        .env("WAM_IOX2_DOMAIN", &domain)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start wamctl");
    let client = drive(&s)
        .env("WAM_CLIENT_DOMAIN", &domain)
        .env_remove("WAM_IOX2_DOMAIN")
        .output()
        .expect("run the client");
    let wamctl = wamctl.wait_with_output().expect("wamctl output");
    let said = String::from_utf8_lossy(&client.stdout);
    assert!(
        said.contains(&format!("client domain {domain}")),
        "{}",
        describe(&client)
    );
    check_run(&s, wamctl, client);
}

/// The KV cache of a synthetic hub in both dtypes, read by Python in place: every value's bits
/// against the integrity pattern (recomputed with numpy), the views' shapes, and the float32
/// conversion (`read_kv.py`).
#[test]
fn a_python_client_reads_the_kv_cache_in_place_in_both_dtypes() {
    // Both dtypes, and a hub that also publishes the raw keys section (`[hub] raw_keys`).
    for (dtype, raw) in [("bf16", false), ("f32", false), ("bf16", true)] {
        let s = Scratch::new(&format!("py-kv-{dtype}-{raw}"));
        let mut text = PIPELINE
            .replace(
                "[pipeline]\n",
                &format!("[pipeline]\nkv_dtype = \"{dtype}\"\n"),
            )
            .replace("source = \"model\"", "source = \"synthetic\"")
            .replace("[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n", "");
        if raw {
            text = text.replace("[hub]\n", "[hub]\nraw_keys = true\n");
        }
        let config = s.config(&text);
        let mut client = Command::new(python());
        client
            .arg(client_script("read_kv.py"))
            .args([&s.ns, "20", dtype, "sum"])
            .args(raw.then_some("raw"))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let (wamctl, client) = run_beside_pipeline(&s, &config, &mut client);
        assert!(client.status.success(), "client: {}", describe(&client));
        let said = String::from_utf8_lossy(&client.stdout);
        assert!(said.contains(&format!("read 20 {dtype} caches")), "{said}");
        assert_eq!(said.contains("with raw keys"), raw, "{said}");
        assert!(wamctl.status.success(), "wamctl: {}", describe(&wamctl));
    }
}

/// A LIBERO episode from Python against the demo pipeline with camera frames and the tiny
/// checkpoint's dataset statistics (`drive_libero.py`): `WamClient.step` composes the two renders
/// and the 8-dim state, the hub normalizes the state, and `ActionChunkBroker` hands out the
/// settle actions, then each denormalized chunk's rows with the gripper mapped and binarized,
/// replanning every 10; a head without statistics is refused. Every hop of the report sees
/// every frame.
#[test]
fn a_libero_episode_from_python_executes_the_denormalized_chunks() {
    let s = Scratch::new("py-libero");
    let stats = repo_root().join("tests/data/checkpoints/fastwam_tiny_dataset_stats.json");
    let stats = stats.display();
    let config = s.config(&format!(
        r#"
[pipeline]
frames = 5
rate_hz = 50.0
delivery = "lossless"
drain_timeout_s = 5.0
ready_timeout_s = 60.0

[frames]
latent_size = [1, 14, 28]

[producer]
external = true

[hub]
source = "model"
preset = "demo"
stats = "{stats}"

[hub.vae]

[heads.act]
kind = "action"
preset = "demo"
stats = "{stats}"

[heads.raw]
kind = "action"
preset = "demo"
"#
    ));
    let mut client = Command::new(python());
    client
        .arg(client_script("drive_libero.py"))
        .args([&s.ns, "4", "act", "raw"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let (wamctl, client) = run_beside_pipeline(&s, &config, &mut client);
    assert!(client.status.success(), "client: {}", describe(&client));
    assert!(
        String::from_utf8_lossy(&client.stdout)
            .contains("libero loop: 30 settle steps, 4 chunks, 40 executed actions"),
        "{}",
        describe(&client)
    );
    assert!(wamctl.status.success(), "wamctl: {}", describe(&wamctl));
    let summary = s.summary();
    assert_eq!(summary["frames"], 5, "{summary}");
    for hop in ["hub.vae", "hub.compute", "e2e[act]", "e2e[raw]"] {
        assert_eq!(summary["hops"][hop]["count"], 5, "{hop}: {summary}");
    }
}

/// The producer's camera frames from image files (`[producer] camera_layout = "libero"` and
/// `"robotwin"`) equal the Python client's (`wam_client.embodiments`) from the same PNGs, byte
/// for byte (`check_camera_frames.py`): Pillow's bilinear resize, the cover crop, the 180°
/// rotation and the tiling, on renders of the benchmarks' sizes and on sizes that crop, round
/// and upscale.
#[test]
fn the_producers_camera_frames_equal_the_python_clients() {
    use image::RgbImage;
    use wam_runtime::config::CameraLayout;
    let s = Scratch::new("py-frames");
    let root = s.dir.join("cameras");
    let mut seed = 0x9e37_79b9u32;
    let mut noise = |w: u32, h: u32| {
        RgbImage::from_fn(w, h, |x, y| {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            // Smooth gradients plus noise: the resize's weights all matter.
            let n = (seed >> 24) as u8;
            image::Rgb([(x * 255 / w) as u8 ^ (n & 15), (y * 255 / h) as u8, n])
        })
    };
    /// A layout, its directory, its cameras, each camera's image sizes and the frame's size.
    type Case<'a> = (
        CameraLayout,
        &'a str,
        &'a [&'a str],
        &'a [(u32, u32)],
        (u32, u32),
    );
    let cases: [Case; 2] = [
        (
            CameraLayout::Libero,
            "libero",
            &["0_agentview", "1_wrist"],
            &[(256, 256), (300, 200), (100, 80)],
            (224, 448),
        ),
        (
            CameraLayout::Robotwin,
            "robotwin",
            &["0_head", "1_left", "2_right"],
            &[(640, 480), (320, 240), (200, 150)],
            (384, 320),
        ),
    ];
    for (layout, name, cams, sizes, (h, w)) in cases {
        for cam in cams {
            let dir = root.join(name).join(cam);
            std::fs::create_dir_all(&dir).expect("camera dir");
            for (i, &(iw, ih)) in sizes.iter().enumerate() {
                noise(iw, ih)
                    .save(dir.join(format!("{i:03}.png")))
                    .expect("write png");
            }
        }
        let frames = producer::images::load_frames(&root.join(name), layout, h, w)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(frames.len(), sizes.len());
        std::fs::write(root.join(format!("{name}.rgb")), frames.concat()).expect("write frames");
    }
    let out = Command::new(python())
        .arg(client_script("check_camera_frames.py"))
        .arg(&root)
        .output()
        .expect("run python");
    assert!(out.status.success(), "{}", describe(&out));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("camera frames match: 6 frames"),
        "{}",
        describe(&out)
    );
}
