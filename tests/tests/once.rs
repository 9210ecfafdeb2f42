//! The offline one-shot modes chained: `hub-worker once` → `head-worker once` (DESIGN §8).

use std::process::Command;
use wam_tests::{bin_dir, describe, Scratch};

#[test]
fn hub_once_then_head_once_give_actions_and_fused_kv() {
    let s = Scratch::new("once");
    let config = s.config(
        "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[frames]\nlatent_size = [1, 4, 4]\n[heads.act]\nkind = \"action\"\npreset = \"tiny\"\n",
    );
    let obs = s.dir.join("obs.safetensors");
    let latent: Vec<f32> = (0..64).map(|i| (i as f32 * 0.3).sin()).collect();
    dit::weights::save_safetensors(
        &obs,
        &[
            ("latent".into(), vec![4, 1, 4, 4], latent),
            ("context".into(), vec![3, 16], vec![0.1; 48]),
            ("proprio".into(), vec![3], vec![0.5, -0.5, 0.25]),
        ],
        false,
        None,
    )
    .unwrap();
    let kv = s.dir.join("kv.safetensors");
    let out = Command::new(bin_dir().join("hub-worker"))
        .args(["once", "--config"])
        .arg(&config)
        .arg("--input")
        .arg(&obs)
        .arg("--output")
        .arg(&kv)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", describe(&out));
    let noise = s.dir.join("noise.safetensors");
    dit::weights::save_safetensors(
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
    let f = dit::SafetensorsFile::open(&actions).unwrap();
    let (shape, a1) = f.tensor_any_shape("actions").unwrap();
    assert_eq!(shape, vec![4, 3]);
    assert!(a1.iter().all(|v| v.is_finite()));
    // tiny: L_a = 2, S_v = 4, D'_a = 2 x 8.
    assert_eq!(f.shape("fused_k"), Some(&[2usize, 4, 16][..]));
    assert_eq!(f.shape("fused_v"), Some(&[2usize, 4, 16][..]));
    drop(f);
    // Deterministic: the same inputs give the same actions.
    assert!(run_head().status.success());
    let (_, a2) = dit::SafetensorsFile::open(&actions)
        .unwrap()
        .tensor_any_shape("actions")
        .unwrap();
    assert_eq!(a1, a2);
}
