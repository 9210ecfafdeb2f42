//! Instructions as text, offline: `wamctl prompt encode` writes Fast-WAM's prompt-cache file
//! for a task with the pipeline's `[text_encoder]` (the tiny UMT5 fixture of `tests/data/text`),
//! `wamctl prompt list` lists it, and `wamctl convert prompts` turns it into the hub's prompts
//! file with the same values; bad input (a truncated weights file, a tokenizer of another
//! vocabulary, an empty task, a pipeline without `[text_encoder]`) is a clear error, and a
//! 10 000-character task is cut to `text_len` tokens as Wan cuts it.

use checkpoint::Checkpoint;
use std::path::Path;
use std::process::{Command, Output};
use text_encoder::prompt::{prompt_sha256, PromptEncoder};
use wam_tests::{bin_dir, describe, repo_root, tiny_text_encoder, Scratch};

fn pipeline(weights: &Path, vocab: usize) -> String {
    let hub = "[hub]\npreset = \"tiny\"\ntext_len = 64\n\n[hub.model]\ntext_dim = 64\n\n[heads.sum]\nkind = \"checksum\"\n";
    format!("{hub}{}", tiny_text_encoder(weights, vocab))
}

/// Writes a pipeline file of its own name into the scratch directory.
fn config_file(s: &Scratch, name: &str, text: &str) -> std::path::PathBuf {
    let p = s.dir.join(name);
    std::fs::write(&p, text).expect("write config");
    p
}

fn wamctl(args: &[&str]) -> Output {
    Command::new(bin_dir().join("wamctl"))
        .args(args)
        .output()
        .expect("run wamctl")
}

#[test]
fn prompt_encode_writes_fast_wams_cache_file_and_convert_reads_it_back() {
    let s = Scratch::new("prompt-encode");
    let weights = repo_root().join("tests/data/text/umt5_tiny_enc_bf16.pth");
    let config = s.config(&pipeline(&weights, 512));
    let cache = s.dir.join("cache");
    let task = "pick up the 3 red cubes";
    let out = wamctl(&[
        "prompt",
        "encode",
        task,
        "--config",
        config.to_str().unwrap(),
        "--out",
        cache.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", describe(&out));
    // Fast-WAM's template, then the sha256 of the whole prompt names the file.
    let prompt = format!(
        "A video recorded from a robot's point of view executing the following instruction: {task}"
    );
    let sha = prompt_sha256(&prompt);
    let file = cache.join(format!("{sha}.t5_len64.wan22ti2v5b.pt"));
    let c = Checkpoint::open(&file).unwrap_or_else(|e| panic!("{e}: {}", describe(&out)));
    assert_eq!(c.shape("context"), Some(&[64, 64][..]));
    assert!(c.is_bf16("context"));
    let (_, mask) = c.bools_any_shape("mask").expect("mask");
    let tokens = mask.iter().filter(|&&m| m).count();
    assert!(mask[..tokens].iter().all(|&m| m) && tokens < 64, "{mask:?}");
    // The same prompt through the encoder in this process: the file holds its rows in bf16
    // and zeros after the real tokens.
    let cfg = wam_runtime::PipelineConfig::load(&config).expect("config");
    let mut encoder = PromptEncoder::load(cfg.text_encoder.as_ref().unwrap()).expect("load");
    let emb = encoder.embed(&prompt).expect("embed");
    assert_eq!(emb.tokens, tokens);
    let (_, stored) = c.tensor_any_shape("context").expect("context");
    for (i, (&got, &want)) in stored.iter().zip(&emb.context).enumerate() {
        let want = kv_format::dtype::from_bf16(kv_format::dtype::to_bf16(want));
        assert_eq!(got, want, "value {i}");
    }
    assert!(stored[tokens * 64..].iter().all(|&v| v == 0.0));
    let list = wamctl(&["prompt", "list", cache.to_str().unwrap()]);
    assert!(list.status.success(), "{}", describe(&list));
    let said = String::from_utf8_lossy(&list.stdout);
    assert!(
        said.contains(&sha) && said.contains(&format!("{tokens} tokens")),
        "{said}"
    );
    // `convert prompts` reads it as it reads Fast-WAM's own cache.
    let prompts = s.dir.join("prompts.safetensors");
    let conv = wamctl(&[
        "convert",
        "prompts",
        cache.to_str().unwrap(),
        "--out",
        prompts.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(conv.status.success(), "{}", describe(&conv));
    let (shape, converted) = Checkpoint::open(&prompts)
        .expect("prompts file")
        .tensor_any_shape(&sha)
        .expect("the prompt's tensor");
    assert_eq!(shape, [64, 64]);
    assert_eq!(converted, stored);
}

#[test]
fn bad_prompt_input_is_a_clear_error() {
    let s = Scratch::new("prompt-bad");
    let good = repo_root().join("tests/data/text/umt5_tiny_enc.safetensors");
    let cache = s.dir.join("cache");
    let encode = |config: &Path, task: &str| {
        wamctl(&[
            "prompt",
            "encode",
            task,
            "--config",
            config.to_str().unwrap(),
            "--out",
            cache.to_str().unwrap(),
        ])
    };
    let fails_with = |out: Output, words: &[&str]| {
        assert!(!out.status.success(), "{}", describe(&out));
        let err = String::from_utf8_lossy(&out.stderr);
        for w in words {
            assert!(err.contains(w), "{w:?} not in: {}", describe(&out));
        }
    };
    // A weights file cut in half.
    let bytes = std::fs::read(&good).expect("fixture");
    let cut = s.dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let config = config_file(&s, "cut.toml", &pipeline(&cut, 512));
    fails_with(encode(&config, "open the drawer"), &["cut.safetensors"]);
    // A tokenizer of 504 ids for an embedding of 256 rows.
    let config = config_file(&s, "vocab.toml", &pipeline(&good, 256));
    fails_with(
        encode(&config, "open the drawer"),
        &["504 ids", "256 rows", "vocab"],
    );
    // An empty task.
    let config = config_file(&s, "good.toml", &pipeline(&good, 512));
    fails_with(encode(&config, "  "), &["task is empty"]);
    // A pipeline without [text_encoder].
    let text = pipeline(&good, 512);
    let without = config_file(
        &s,
        "without.toml",
        &text[..text.find("[text_encoder]").unwrap()],
    );
    fails_with(encode(&without, "open the drawer"), &["no [text_encoder]"]);
    // A task of 10 000 characters is cut to text_len tokens, </s> kept, and logged.
    let long = "put the bowl on the plate ".repeat(385);
    let out = encode(&config, &long[..10_000]);
    assert!(out.status.success(), "{}", describe(&out));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("cut to text_len = 64"),
        "{}",
        describe(&out)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("64 tokens of 64"));
}

/// A prompt longer than a frame carries (`PROMPT_TEXT_MAX` bytes) is encoded from the bytes it
/// carries exactly as the whole prompt is (both cut to `text_len` tokens), and refused where
/// those bytes give too few tokens to be sure.
#[test]
fn a_prompt_cut_by_the_frame_encodes_as_the_whole_one_or_is_refused() {
    let s = Scratch::new("prompt-cut");
    let weights = repo_root().join("tests/data/text/umt5_tiny_enc.safetensors");
    let config = s.config(&pipeline(&weights, 512));
    let cfg = wam_runtime::PipelineConfig::load(&config).unwrap();
    let mut encoder = PromptEncoder::load(cfg.text_encoder.as_ref().unwrap()).unwrap();
    let long = "put the bowl on the plate ".repeat(385)[..10_000].to_string();
    let mut frame = shm_types::FrameHeader::default();
    frame.set_prompt(&long);
    assert_eq!(frame.prompt_truncated, 1);
    let carried = frame.prompt_text().to_string();
    assert_eq!(carried.len(), shm_types::PROMPT_TEXT_MAX);
    let whole = encoder.embed(&long).unwrap();
    let cut = encoder.embed_cut(&carried).unwrap();
    assert!(whole.total_tokens > 64 && whole.tokens == 64);
    assert_eq!(
        cut.context, whole.context,
        "the carried bytes give the whole prompt's context"
    );
    assert_eq!(cut.mask, whole.mask);
    // 1023 bytes of one long word: no word boundary, nothing certain.
    let e = encoder
        .embed_cut(&"x".repeat(1023))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("1023 bytes") && e.contains("of the 64 tokens"),
        "{e}"
    );
}
