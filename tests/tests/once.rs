//! The offline one-shot modes chained: `hub-worker once` → `head-worker once` (docs/design.md §8).

use std::process::Command;
use wam_tests::{bin_dir, describe, tiny_hub_cache, Scratch};

/// Both once modes chained in both cache dtypes (`[pipeline] kv_dtype`): the cache file holds
/// that dtype, the head reads it as it is, and the actions from the bf16 cache lie within 2e-2
/// of those from the f32 cache (docs/design.md §11).
#[test]
fn hub_once_then_head_once_give_actions_and_fused_kv() {
    let from_f32 = chain("f32");
    let from_bf16 = chain("bf16");
    let e = kernels::reference::max_rel(&from_bf16, &kernels::reference::f64s(&from_f32));
    assert!(
        e <= 2e-2,
        "actions from the bf16 cache differ by {e:e}: {from_bf16:?} vs {from_f32:?}"
    );
}

/// `hub-worker once` then `head-worker once` with the pipeline's cache in `kv_dtype`: the actions.
fn chain(kv_dtype: &str) -> Vec<f32> {
    let s = Scratch::new(&format!("once-{kv_dtype}"));
    let config = s.config(&format!(
        "[pipeline]\nkv_dtype = \"{kv_dtype}\"\n[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[frames]\nlatent_size = [1, 4, 4]\n[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n",
    ));
    let kv = tiny_hub_cache(&s, &config);
    let file = checkpoint::Checkpoint::open(&kv).unwrap();
    assert!(["k", "v", "context"]
        .iter()
        .all(|n| file.is_bf16(n) == (kv_dtype == "bf16")));
    drop(file);
    let noise = s.dir.join("noise.safetensors");
    checkpoint::weights::save_safetensors(
        &noise,
        &[("noise".into(), vec![4, 3], vec![0.3; 12])],
        false,
        None,
    )
    .unwrap();
    let actions = s.dir.join("actions.safetensors");
    let run_head = || {
        Command::new(bin_dir().join("head-worker"))
            .args(["once", "--config"])
            .arg(&config)
            .args(["--head", "act", "--kv"])
            .arg(&kv)
            .arg("--noise")
            .arg(&noise)
            .arg("--output")
            .arg(&actions)
            .output()
            .unwrap()
    };
    let out = run_head();
    assert!(out.status.success(), "{}", describe(&out));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains(&format!("a {kv_dtype} cache")), "{log}");
    let f = checkpoint::Checkpoint::open(&actions).unwrap();
    let (shape, a1) = f.tensor_any_shape("actions").unwrap();
    assert_eq!(shape, vec![4, 3]);
    assert!(a1.iter().all(|v| v.is_finite()));
    // tiny: L_a = 2, S_v = 4, D'_a = 2 x 8.
    assert_eq!(f.shape("fused_k"), Some(&[2usize, 4, 16][..]));
    assert_eq!(f.shape("fused_v"), Some(&[2usize, 4, 16][..]));
    drop(f);
    // Deterministic: the same inputs give the same actions.
    assert!(run_head().status.success());
    let (_, a2) = checkpoint::Checkpoint::open(&actions)
        .unwrap()
        .tensor_any_shape("actions")
        .unwrap();
    assert_eq!(a1, a2);
    a1
}

#[test]
fn hub_once_encodes_an_image_with_the_vae_and_writes_its_latent() {
    let s = Scratch::new("once-image");
    let text = "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[hub.vae]\n[frames]\nlatent_size = [1, 4, 4]\n[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n";
    let config = s.config(text);
    let obs = s.dir.join("obs.safetensors");
    let image: Vec<f32> = (0..3 * 64 * 64)
        .map(|i| ((i as f32) * 0.01).sin())
        .collect();
    let context = vec![0.1; 48];
    let proprio = vec![0.5, -0.5, 0.25];
    checkpoint::weights::save_safetensors(
        &obs,
        &[
            ("image".into(), vec![3, 64, 64], image),
            ("context".into(), vec![3, 16], context.clone()),
            ("proprio".into(), vec![3], proprio.clone()),
        ],
        false,
        None,
    )
    .unwrap();
    let hub_once = |config: &std::path::Path, input: &std::path::Path, output: &std::path::Path| {
        Command::new(bin_dir().join("hub-worker"))
            .args(["once", "--config"])
            .arg(config)
            .arg("--input")
            .arg(input)
            .arg("--output")
            .arg(output)
            .output()
            .unwrap()
    };
    let kv = s.dir.join("kv.safetensors");
    let out = hub_once(&config, &obs, &kv);
    assert!(out.status.success(), "{}", describe(&out));
    let f = checkpoint::Checkpoint::open(&kv).unwrap();
    let (shape, latent) = f.tensor_any_shape("latent").unwrap();
    assert_eq!(shape, [4, 1, 4, 4], "latent [z_dim, 1, H/16, W/16]");
    assert!(latent.iter().all(|v| v.is_finite()));
    // The same latent given directly gives the same KV: the image path is the VAE, then the DiT.
    let obs2 = s.dir.join("obs2.safetensors");
    checkpoint::weights::save_safetensors(
        &obs2,
        &[
            ("latent".into(), shape, latent),
            ("context".into(), vec![3, 16], context),
            ("proprio".into(), vec![3], proprio),
        ],
        false,
        None,
    )
    .unwrap();
    let kv2 = s.dir.join("kv2.safetensors");
    let out = hub_once(&config, &obs2, &kv2);
    assert!(out.status.success(), "{}", describe(&out));
    let f2 = checkpoint::Checkpoint::open(&kv2).unwrap();
    for t in ["k", "v"] {
        assert_eq!(
            f.tensor_any_shape(t).unwrap(),
            f2.tensor_any_shape(t).unwrap(),
            "{t}"
        );
    }
    // Without [hub.vae] an image is refused, naming what to add.
    let plain = s.dir.join("plain.toml");
    std::fs::write(&plain, text.replace("[hub.vae]\n", "")).unwrap();
    let out = hub_once(&plain, &obs, &s.dir.join("kv3.safetensors"));
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("needs a [hub.vae] table"),
        "{}",
        describe(&out)
    );
}

/// `head-worker once` runs every kind on one `hub-worker once` cache: MoT's actions, the
/// affordance heatmap (sums to 1 over the frame's 2 x 2 grid), progress in [0, 1], the checksum
/// head's verdict on a model cache (every value finite); and a cache whose `grid` metadata is
/// short is refused naming it.
#[test]
fn head_once_runs_every_kind() {
    let s = Scratch::new("once-kinds");
    let heads = ["mot", "affordance", "progress", "checksum"]
        .map(|k| {
            let preset = if k == "checksum" {
                ""
            } else {
                "preset = \"tiny\"\n"
            };
            format!("[heads.{k}]\nkind = \"{k}\"\n{preset}")
        })
        .join("");
    let config = s.config(&format!(
        "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[frames]\nlatent_size = [1, 4, 4]\n{heads}"
    ));
    let kv = tiny_hub_cache(&s, &config);
    let head_once = |head: &str, kv: &std::path::Path| {
        let output = s.dir.join(format!("{head}.safetensors"));
        let out = Command::new(bin_dir().join("head-worker"))
            .args(["once", "--config"])
            .arg(&config)
            .args(["--head", head, "--kv"])
            .arg(kv)
            .arg("--output")
            .arg(&output)
            .output()
            .unwrap();
        (out, output)
    };
    let read = |p: &std::path::Path, name: &str| {
        checkpoint::Checkpoint::open(p)
            .unwrap()
            .tensor_any_shape(name)
            .unwrap()
    };
    let (out, p) = head_once("mot", &kv);
    assert!(out.status.success(), "{}", describe(&out));
    let (shape, actions) = read(&p, "actions");
    assert_eq!(shape, vec![4, 3]);
    assert!(actions.iter().all(|v| v.is_finite()) && actions.iter().any(|&v| v != 0.0));
    let (out, p) = head_once("affordance", &kv);
    assert!(out.status.success(), "{}", describe(&out));
    let (shape, heat) = read(&p, "heatmap");
    assert_eq!(shape, vec![2, 2]);
    assert!((heat.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{heat:?}");
    assert!(heat.iter().all(|&v| v > 0.0));
    let (out, p) = head_once("progress", &kv);
    assert!(out.status.success(), "{}", describe(&out));
    let (shape, progress) = read(&p, "progress");
    assert_eq!(shape, vec![1]);
    assert!((0.0..=1.0).contains(&progress[0]), "{progress:?}");
    let (out, p) = head_once("checksum", &kv);
    assert!(out.status.success(), "{}", describe(&out));
    let (_, check) = read(&p, "check");
    assert_eq!(
        check,
        vec![1.0, 0.0, -1.0],
        "a model cache of finite values"
    );

    // The same cache with a short grid: refused, naming the metadata.
    let f = checkpoint::Checkpoint::open(&kv).unwrap();
    let tensors: Vec<(String, Vec<usize>, Vec<f32>)> = ["k", "v", "context"]
        .iter()
        .map(|n| {
            let (shape, v) = f.tensor_any_shape(n).unwrap();
            (n.to_string(), shape, v)
        })
        .collect();
    drop(f);
    let bad = s.dir.join("bad-grid.safetensors");
    let meta = std::collections::HashMap::from([("grid".to_string(), "1,2".to_string())]);
    checkpoint::weights::save_safetensors(&bad, &tensors, false, Some(meta)).unwrap();
    let (out, _) = head_once("progress", &bad);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("grid metadata \"1,2\" has 2 values"), "{err}");
}
