//! `wamctl bench text`: a 20-token instruction through UMT5-XXL's encoder at its full width
//! (dim 4096, dim_ffn 10240, 64 heads) with seeded weights, in f32 and bf16, against the time to
//! stream the layers' weights once at the bandwidth measured in the same run. One layer of the 24
//! is timed: every layer is the same work on weights of the same size, so the ratio to the
//! streaming time is the whole encoder's, and the whole encoder's time is 24 times the layer's
//! (the embedding lookup and the final norm are 20 rows).
//!
//! A third row reads the layer's bf16 weights in place from a BF16 safetensors file the suite
//! writes (`Weight::Bf16InPlace`: the text-encoder process's way with a BF16 file). Then the
//! memory of that way at UMT5-XXL's full vocabulary (a 2.1 GB embedding) and one layer: the
//! process's private memory (`RssAnon`) and the file's pages it holds resident (`RssFile`, page
//! cache shared with every other reader of the file) after loading and after one prompt. Only
//! the layers' count differs at 24 layers: each adds 386 MB of file, read in place.

use super::harness::{print_rows, row, time, write_json, write_plot, Roofline};
use anyhow::Result;
use models::umt5::{Config, Umt5Encoder};
use models::Precision;
use std::borrow::Cow;
use std::path::{Path, PathBuf};

/// Tokens of the instruction: Fast-WAM's template is 21 of umt5's on its own; 20 is a short one.
const TOKENS: usize = 20;

pub(super) fn run(threads: usize, out: &PathBuf) -> Result<()> {
    println!("bench text");
    let roof = Roofline::measure(threads);
    let cfg = Config {
        vocab: 1024,
        num_layers: 1,
        ..Config::umt5_xxl()
    };
    let ids: Vec<u32> = (0..TOKENS as u32)
        .map(|i| (i * 37 + 5) % 1000 + 2)
        .collect();
    // First, in a process that has not held the packed weights yet: the memory of reading a
    // BF16 file in place at the full vocabulary.
    let dir = tempfile_dir()?;
    let full = Config {
        num_layers: 1,
        ..Config::umt5_xxl()
    };
    let memory = memory_in_place(
        &dir.join("umt5-xxl-1-layer.safetensors"),
        &full,
        threads,
        &ids,
    )?;
    let mut rows = Vec::new();
    for precision in [Precision::F32, Precision::Bf16] {
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut enc = Umt5Encoder::load(&mut w, cfg.clone(), threads)?;
        let mut outv = vec![0.0f32; TOKENS * cfg.dim];
        let t = time(2, 10, || {
            enc.encode(&ids, &mut outv)
                .expect("ids within the vocabulary");
        });
        let layers = Config::umt5_xxl().num_layers;
        println!(
            "{precision}: the whole encoder ({layers} layers) of a {TOKENS}-token instruction: {:.0} ms (24 x the layer's median)",
            t.median_ms * layers as f64
        );
        rows.push(row(
            ("UMT5-XXL encoder, one layer of 24, 20 tokens", precision),
            enc.flops(TOKENS),
            enc.weight_bytes() as f64,
            t,
            roof,
        ));
    }
    // The same layer, its weights read in place from a BF16 file.
    let file = dir.join("umt5-xxl-layer.safetensors");
    write_bf16_file(&file, &cfg)?;
    let mut c = checkpoint::Checkpoint::open(&file)?;
    let mut w = checkpoint::WithPrecision::new(&mut c, Precision::Bf16);
    let mut enc = Umt5Encoder::load(&mut w, cfg.clone(), threads)?;
    anyhow::ensure!(
        enc.weight_memory().0 == 0,
        "the BF16 file's layer was not read in place"
    );
    let mut outv = vec![0.0f32; TOKENS * cfg.dim];
    let t = time(2, 10, || {
        enc.encode(&ids, &mut outv)
            .expect("ids within the vocabulary");
    });
    rows.push(row(
        (
            "UMT5-XXL encoder, one layer, bf16 in place from a BF16 file",
            Precision::Bf16,
        ),
        enc.flops(TOKENS),
        enc.weight_bytes() as f64,
        t,
        roof,
    ));
    drop(enc);
    let _ = std::fs::remove_dir_all(&dir);
    print_rows(&rows);
    write_plot(out, &rows, "UMT5-XXL layer: time by percentile")?;
    write_json(
        out,
        serde_json::json!({"suite": "text", "threads": threads, "tokens": TOKENS, "roofline": roof, "rows": rows, "memory_in_place": memory}),
    )
}

fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("wam-bench-text-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// `RssAnon` and `RssFile` of this process, in bytes.
fn rss() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
            .unwrap_or(0)
            * 1024
    };
    (field("RssAnon:"), field("RssFile:"))
}

/// The private and file-backed resident memory of an encoder read in place from a BF16 file
/// of `cfg`, after loading it and after one prompt.
fn memory_in_place(
    file: &Path,
    cfg: &Config,
    threads: usize,
    ids: &[u32],
) -> Result<serde_json::Value> {
    write_bf16_file(file, cfg)?;
    let file_bytes = std::fs::metadata(file)?.len();
    let before = rss();
    let mut c = checkpoint::Checkpoint::open(file)?;
    let mut w = checkpoint::WithPrecision::new(&mut c, Precision::Bf16);
    let mut enc = Umt5Encoder::load(&mut w, cfg.clone(), threads)?;
    let loaded = rss();
    let mut outv = vec![0.0f32; TOKENS * cfg.dim];
    enc.encode(ids, &mut outv)
        .expect("ids within the vocabulary");
    let encoded = rss();
    let (private, mapped) = enc.weight_memory();
    let mb = |b: u64| b as f64 / 1e6;
    let delta = |(a, f): (u64, u64)| {
        (
            mb(a.saturating_sub(before.0)),
            mb(f.saturating_sub(before.1)),
        )
    };
    let ((la, lf), (ea, ef)) = (delta(loaded), delta(encoded));
    println!(
        "in place from a BF16 file of {:.0} MB (vocab {}, {} layer): weights {:.1} MB in place, {:.1} MB private; \
         process private memory +{la:.1} MB after loading, +{ea:.1} MB after a {TOKENS}-token prompt; \
         the file's resident pages +{lf:.1} MB, +{ef:.1} MB",
        mb(file_bytes),
        cfg.vocab,
        cfg.num_layers,
        mb(mapped as u64),
        mb(private as u64),
    );
    drop(enc);
    drop(c);
    let _ = std::fs::remove_file(file);
    Ok(serde_json::json!({
        "file_mb": mb(file_bytes), "vocab": cfg.vocab, "layers": cfg.num_layers,
        "weights_in_place_mb": mb(mapped as u64), "weights_private_mb": mb(private as u64),
        "private_after_load_mb": la, "private_after_prompt_mb": ea,
        "file_resident_after_load_mb": lf, "file_resident_after_prompt_mb": ef,
    }))
}

/// A BF16 safetensors file of an encoder of `cfg` in Wan's names, its values a cheap
/// deterministic pattern of the scale of trained weights (the norms 1).
fn write_bf16_file(path: &Path, cfg: &Config) -> Result<()> {
    let (d, da, df) = (cfg.dim, cfg.dim_attn, cfg.dim_ffn);
    let mut shapes: Vec<(String, Vec<usize>)> =
        vec![("token_embedding.weight".into(), vec![cfg.vocab, d])];
    for j in 0..cfg.num_layers {
        let p = format!("blocks.{j}");
        for (name, shape) in [
            ("norm1.weight", vec![d]),
            ("attn.q.weight", vec![da, d]),
            ("attn.k.weight", vec![da, d]),
            ("attn.v.weight", vec![da, d]),
            ("attn.o.weight", vec![d, da]),
            (
                "pos_embedding.embedding.weight",
                vec![cfg.num_buckets, cfg.num_heads],
            ),
            ("norm2.weight", vec![d]),
            ("ffn.gate.0.weight", vec![df, d]),
            ("ffn.fc1.weight", vec![df, d]),
            ("ffn.fc2.weight", vec![d, df]),
        ] {
            shapes.push((format!("{p}.{name}"), shape));
        }
    }
    shapes.push(("norm.weight".into(), vec![d]));
    let tensors: Vec<(String, checkpoint::save::RawTensor)> = shapes
        .into_iter()
        .enumerate()
        .map(|(t, (name, shape))| {
            let n: usize = shape.iter().product();
            let norm = name.ends_with("norm1.weight")
                || name.ends_with("norm2.weight")
                || name == "norm.weight";
            let bytes: Vec<u8> = (0..n)
                .flat_map(|i| {
                    let v = if norm {
                        1.0
                    } else {
                        let h = (i as u64 ^ (t as u64) << 40).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                        ((h >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.05
                    };
                    kernels::bf16::to_bf16(v).to_le_bytes()
                })
                .collect();
            (
                name,
                checkpoint::save::RawTensor {
                    dtype: checkpoint::Dtype::BF16,
                    shape,
                    bytes: Cow::Owned(bytes),
                },
            )
        })
        .collect();
    checkpoint::save::save_raw(path, &tensors, None)?;
    Ok(())
}
