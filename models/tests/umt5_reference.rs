//! UMT5's encoder against a literal f64 reference of Wan's `wan/modules/t5.py`: every row of
//! `text_len` computed with the padded keys masked out, as upstream does, so the comparison of the
//! real rows also checks that computing only them is exact. The tiny fixture encoder
//! (`tests/data/text`, every weight a bf16 value) in its layouts (Wan's `.pth` in F32 and BF16,
//! DiffSynth's safetensors, transformers' shards), at f32 (within 1e-4) and bf16 precision
//! (within 2e-2); and one layer at the umt5-xxl width with seeded weights.

use checkpoint::published::open_umt5;
use checkpoint::weights::{Capture, Seeded, WithPrecision};
use checkpoint::Checkpoint;
use models::umt5::{relative_bucket, Config, EncodeError, Umt5Encoder};
use models::Precision;
use std::collections::HashMap;
use std::path::PathBuf;

fn text_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/data/text")
}

/// The tiny fixture's dims (`tests/data/text/README.md`).
fn tiny() -> Config {
    Config {
        vocab: 512,
        dim: 64,
        dim_attn: 64,
        dim_ffn: 160,
        num_heads: 4,
        num_layers: 3,
        num_buckets: 32,
        max_distance: 128,
        eps: 1e-6,
        text_len: 16,
    }
}

/// The bucket as the fixture's README writes it out, in f64.
fn bucket_f64(rel: i64, buckets: usize, max_distance: usize) -> usize {
    let half = buckets / 2;
    let base = if rel > 0 { half } else { 0 };
    let n = rel.unsigned_abs() as f64;
    let exact = (half / 2) as f64;
    if n < exact {
        return base + n as usize;
    }
    let large = exact
        + ((n / exact).ln() / (max_distance as f64 / exact).ln() * (half as f64 - exact)).trunc();
    base + (large as usize).min(half - 1)
}

fn rms(x: &[f64], w: &[f64], eps: f64) -> Vec<f64> {
    let ms = x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64;
    x.iter()
        .zip(w)
        .map(|(v, g)| v / (ms + eps).sqrt() * g)
        .collect()
}

/// `y = x · Wᵀ` for W `[out, in]` row-major.
fn linear(x: &[f64], w: &[f64], out: usize) -> Vec<f64> {
    let k = x.len();
    (0..out)
        .map(|o| (0..k).map(|i| x[i] * w[o * k + i]).sum())
        .collect()
}

fn gelu_tanh(x: f64) -> f64 {
    0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
}

/// Upstream's encoder on `ids` padded with `<pad>` (0) to `text_len`, mask 1 on the real ones:
/// every row computed, padded keys excluded from every softmax. Returns all `text_len` rows.
fn reference(t: &HashMap<String, Vec<f64>>, cfg: &Config, ids: &[u32]) -> Vec<Vec<f64>> {
    let (l, d, da, heads) = (cfg.text_len, cfg.dim, cfg.dim_attn, cfg.num_heads);
    let hd = da / heads;
    let real = ids.len();
    let emb = &t["token_embedding.weight"];
    let mut x: Vec<Vec<f64>> = (0..l)
        .map(|i| {
            let id = if i < real { ids[i] as usize } else { 0 };
            emb[id * d..(id + 1) * d].to_vec()
        })
        .collect();
    for j in 0..cfg.num_layers {
        let g = |n: &str| &t[&format!("blocks.{j}.{n}")];
        let h: Vec<Vec<f64>> = x
            .iter()
            .map(|r| rms(r, g("norm1.weight"), cfg.eps))
            .collect();
        let q: Vec<Vec<f64>> = h
            .iter()
            .map(|r| linear(r, g("attn.q.weight"), da))
            .collect();
        let k: Vec<Vec<f64>> = h
            .iter()
            .map(|r| linear(r, g("attn.k.weight"), da))
            .collect();
        let v: Vec<Vec<f64>> = h
            .iter()
            .map(|r| linear(r, g("attn.v.weight"), da))
            .collect();
        let bias = g("pos_embedding.embedding.weight");
        for i in 0..l {
            let mut att = vec![0.0; da];
            for hh in 0..heads {
                let logits: Vec<f64> = (0..l)
                    .map(|jj| {
                        if jj >= real {
                            return f64::NEG_INFINITY;
                        }
                        let dot: f64 = (0..hd)
                            .map(|c| q[i][hh * hd + c] * k[jj][hh * hd + c])
                            .sum();
                        let b = bucket_f64(jj as i64 - i as i64, cfg.num_buckets, cfg.max_distance);
                        dot + bias[b * heads + hh]
                    })
                    .collect();
                let m = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = logits.iter().map(|z| (z - m).exp()).collect();
                let s: f64 = e.iter().sum();
                for jj in 0..l {
                    for c in 0..hd {
                        att[hh * hd + c] += e[jj] / s * v[jj][hh * hd + c];
                    }
                }
            }
            let o = linear(&att, g("attn.o.weight"), d);
            for (a, b) in x[i].iter_mut().zip(o) {
                *a += b;
            }
        }
        for row in x.iter_mut() {
            let h = rms(row, g("norm2.weight"), cfg.eps);
            let gate = linear(&h, g("ffn.gate.0.weight"), cfg.dim_ffn);
            let fc1 = linear(&h, g("ffn.fc1.weight"), cfg.dim_ffn);
            let mid: Vec<f64> = gate
                .iter()
                .zip(&fc1)
                .map(|(a, b)| gelu_tanh(*a) * b)
                .collect();
            for (a, b) in row.iter_mut().zip(linear(&mid, g("ffn.fc2.weight"), d)) {
                *a += b;
            }
        }
    }
    x.iter()
        .map(|r| rms(r, &t["norm.weight"], cfg.eps))
        .collect()
}

fn tensors_of(c: &Checkpoint) -> HashMap<String, Vec<f64>> {
    c.names()
        .iter()
        .map(|n| {
            let (_, v) = c.tensor_any_shape(n).expect("tensor");
            (n.to_string(), v.into_iter().map(f64::from).collect())
        })
        .collect()
}

fn assert_close(got: &[f32], want: &[Vec<f64>], n: usize, tol: f64, what: &str) {
    let d = want[0].len();
    for (i, row) in want.iter().enumerate().take(n) {
        for (c, &w) in row.iter().enumerate() {
            let g = f64::from(got[i * d + c]);
            assert!(
                (g - w).abs() <= tol * w.abs().max(1.0),
                "{what}: row {i} col {c}: {g} against the reference's {w}"
            );
        }
    }
}

#[test]
fn buckets_match_the_formula_in_f64() {
    for rel in -300i64..=300 {
        assert_eq!(
            relative_bucket(rel, 32, 128),
            bucket_f64(rel, 32, 128),
            "rel {rel}"
        );
    }
    // Exact near zero, the positive side offset by half, the far ends in the last buckets.
    assert_eq!(relative_bucket(0, 32, 128), 0);
    assert_eq!(relative_bucket(3, 32, 128), 19);
    assert_eq!(relative_bucket(-3, 32, 128), 3);
    assert_eq!(relative_bucket(1000, 32, 128), 31);
    assert_eq!(relative_bucket(-1000, 32, 128), 15);
}

#[test]
fn the_tiny_encoder_matches_the_reference_in_every_layout_and_precision() {
    let dir = text_dir();
    let cfg = tiny();
    // Ids of the tokenizer's range, `</s>` (1) last; a single token; sentinels and repeats.
    let prompts: [&[u32]; 3] = [
        &[37, 250, 4, 499, 88, 1],
        &[1],
        &[500, 503, 12, 12, 12, 7, 300, 1],
    ];
    let native = open_umt5(&dir.join("umt5_tiny_enc.pth")).expect("open .pth");
    let t = tensors_of(&native);
    for layout in [
        "umt5_tiny_enc.pth",
        "umt5_tiny_enc_bf16.pth",
        "umt5_tiny_enc.safetensors",
        "hf",
    ] {
        for (precision, tol) in [(Precision::F32, 1e-4), (Precision::Bf16, 2e-2)] {
            // One thread (heads one after the other) and two (heads in parallel).
            for threads in [1, 2] {
                let mut c =
                    open_umt5(&dir.join(layout)).unwrap_or_else(|e| panic!("{layout}: {e}"));
                let mut w = WithPrecision::new(&mut c, precision);
                let mut enc = Umt5Encoder::load(&mut w, cfg.clone(), threads)
                    .unwrap_or_else(|e| panic!("{layout}: {e}"));
                // A BF16 file at bf16 is read in place (its products on the file's rows, its
                // embedding looked up in the map); every other pairing holds its weights. Only
                // the first .pth is F32; the other fixtures are BF16.
                let (private, mapped) = enc.weight_memory();
                if layout != "umt5_tiny_enc.pth" && precision == Precision::Bf16 {
                    assert_eq!(private, 0, "{layout}: nothing private");
                    assert!(mapped > 0);
                } else {
                    assert_eq!(mapped, 0, "{layout} at {precision}: nothing in place");
                }
                for ids in prompts {
                    let want = reference(&t, &cfg, ids);
                    let mut got = vec![0.0f32; ids.len() * cfg.dim];
                    enc.encode(ids, &mut got).expect("encode");
                    let what = format!(
                        "{layout} at {precision} on {threads} threads, {} tokens",
                        ids.len()
                    );
                    assert_close(&got, &want, ids.len(), tol, &what);
                }
            }
        }
    }
}

#[test]
fn bad_ids_and_lengths_are_errors_that_say_why() {
    let mut c = open_umt5(&text_dir().join("umt5_tiny_enc.safetensors")).expect("open");
    let mut enc = Umt5Encoder::load(&mut c, tiny(), 1).expect("load");
    let mut out = vec![0.0; 64 * 32];
    assert_eq!(enc.encode(&[], &mut out), Err(EncodeError::Empty));
    assert_eq!(
        enc.encode(&[5; 17], &mut out),
        Err(EncodeError::TooLong {
            tokens: 17,
            text_len: 16
        })
    );
    let e = enc.encode(&[5, 512, 1], &mut out).unwrap_err();
    assert_eq!(
        e,
        EncodeError::Id {
            id: 512,
            position: 1,
            vocab: 512
        }
    );
    assert!(e.to_string().contains("another vocabulary"), "{e}");
    // A file without a layer's tensors names the first one missing.
    let mut cfg = tiny();
    cfg.num_layers = 4;
    let e = Umt5Encoder::load(&mut c, cfg, 1)
        .err()
        .expect("a fourth layer is missing");
    assert!(e.to_string().contains("blocks.3."), "{e}");
}

#[test]
fn one_layer_at_the_umt5_xxl_width_matches_the_reference() {
    let cfg = Config {
        vocab: 64,
        num_layers: 1,
        text_len: 8,
        ..Config::umt5_xxl()
    };
    let mut seeded = Capture::new(Seeded::new(11));
    let mut enc = Umt5Encoder::load(&mut seeded, cfg.clone(), 2).expect("load");
    let t: HashMap<String, Vec<f64>> = seeded
        .tensors
        .iter()
        .map(|(n, _, v)| (n.clone(), v.iter().map(|&x| f64::from(x)).collect()))
        .collect();
    let ids = [3u32, 17, 1];
    let want = reference(&t, &cfg, &ids);
    let mut got = vec![0.0f32; ids.len() * cfg.dim];
    enc.encode(&ids, &mut got).expect("encode");
    assert_close(&got, &want, ids.len(), 1e-4, "umt5-xxl width, f32");
    let mut bf16 = WithPrecision::new(&mut seeded.inner, Precision::Bf16);
    let mut enc = Umt5Encoder::load(&mut bf16, cfg.clone(), 2).expect("load bf16");
    enc.encode(&ids, &mut got).expect("encode");
    assert_close(&got, &want, ids.len(), 2e-2, "umt5-xxl width, bf16");
}
