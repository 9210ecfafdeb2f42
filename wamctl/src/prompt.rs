//! `wamctl prompt`: instructions as text, offline (docs/design.md §10).
//!
//! - `encode "TASK" [--template T] --config P --out DIR`: the task put into the template (the
//!   pipeline's `[producer] prompt_template` by default), encoded by `[text_encoder]`, written as
//!   Fast-WAM's prompt-cache file `{sha256}.t5_len{L}.wan22ti2v5b.pt` in DIR (which
//!   `wamctl convert prompts` turns into the hub's prompts file);
//! - `list DIR`: the cache files of DIR, each with its token count, shape and dtype.

use anyhow::{anyhow, bail, Result};
use checkpoint::Checkpoint;
use clap::Subcommand;
use std::path::{Path, PathBuf};
use text_encoder::prompt::PromptEncoder;

#[derive(Subcommand)]
pub enum PromptCmd {
    /// Encode a task with the pipeline's [text_encoder] into Fast-WAM's prompt-cache file in DIR.
    Encode {
        /// The instruction, e.g. "put the black bowl on the plate".
        task: String,
        /// The prompt template, `{task}` replaced by the task (default: the pipeline's
        /// [producer] prompt_template, Fast-WAM's).
        #[arg(long)]
        template: Option<String>,
        /// The pipeline file whose [text_encoder] encodes it.
        #[arg(long)]
        config: PathBuf,
        /// The cache directory to write into.
        #[arg(long)]
        out: PathBuf,
    },
    /// List a prompt cache: each file's sha256, tokens, shape and dtype.
    List { dir: PathBuf },
}

pub fn run(cmd: PromptCmd) -> Result<i32> {
    match cmd {
        PromptCmd::Encode {
            task,
            template,
            config,
            out,
        } => encode(&task, template.as_deref(), &config, &out),
        PromptCmd::List { dir } => list(&dir),
    }
}

fn encode(task: &str, template: Option<&str>, config: &Path, out: &Path) -> Result<i32> {
    let cfg = wam_runtime::PipelineConfig::load(config)?;
    let te = cfg.text_encoder.as_ref().ok_or_else(|| {
        anyhow!(
            "{} has no [text_encoder] table: give its `weights` and `tokenizer` (and `preset = \"umt5-xxl\"`)",
            config.display()
        )
    })?;
    if task.trim().is_empty() {
        bail!("the task is empty: give the instruction, e.g. \"put the black bowl on the plate\"");
    }
    let template = template.unwrap_or(&cfg.producer.prompt_template);
    if !template.contains("{task}") {
        bail!("--template {template:?} has no {{task}}");
    }
    let prompt = wam_runtime::config::apply_template(template, task);
    let loading = std::time::Instant::now();
    let mut encoder = PromptEncoder::load(te)?;
    let loaded_s = loading.elapsed().as_secs_f64();
    let encoding = std::time::Instant::now();
    let emb = encoder.embed(&prompt)?;
    let encode_ms = encoding.elapsed().as_secs_f64() * 1e3;
    if emb.total_tokens > emb.tokens {
        tracing::warn!(
            "the prompt is {} tokens: cut to text_len = {} ({} kept, </s> last), as Wan cuts it",
            emb.total_tokens,
            emb.mask.len(),
            emb.tokens
        );
    }
    let path = emb.write_cache(out)?;
    println!(
        "{} ({} tokens of {}, [{}, {}] bf16; loaded in {loaded_s:.1} s, encoded in {encode_ms:.1} ms at {}): {prompt:?}",
        path.display(),
        emb.tokens,
        emb.mask.len(),
        emb.mask.len(),
        encoder.model().dim,
        te.precision
    );
    Ok(0)
}

fn list(dir: &Path) -> Result<i32> {
    let files = crate::convert::prompts::cache_files(dir)?;
    for f in &files {
        let c = Checkpoint::open(f)?;
        let (shape, dtype) = match (c.shape("context"), c.dtype("context")) {
            (Some(s), Some(d)) => (s.to_vec(), d.name().to_string()),
            _ => bail!("{}: no `context` tensor", f.display()),
        };
        let (_, mask) = c.bools_any_shape("mask")?;
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned());
        println!(
            "{}  {} tokens  context {shape:?} {dtype}",
            name.unwrap_or_default(),
            mask.iter().filter(|&&m| m).count()
        );
    }
    Ok(0)
}
