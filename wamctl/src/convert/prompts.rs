//! `wamctl convert prompts`: Fast-WAM's text-embedding cache, one
//! `{sha256(prompt)}.t5_len{L}.<model>.pt` per prompt holding `{"context": [L, text_dim],
//! "mask": bool [L]}`, into the hub's prompts file: one `[L, text_dim]` tensor per prompt named
//! by the sha256 of its file name, the rows whose mask is false zeroed (as Fast-WAM zeroes them
//! when it loads them), the dtype kept.

use anyhow::{bail, Context, Result};
use checkpoint::weights::RawTensor;
use checkpoint::{Checkpoint, Dtype};
use std::path::Path;

/// The sha256 and L of a cache file's name, if it is one.
fn parse_name(name: &str) -> Option<(String, usize)> {
    let (sha, rest) = name.split_once('.')?;
    let len = rest
        .strip_prefix("t5_len")?
        .split('.')
        .next()?
        .parse()
        .ok()?;
    let hex = sha.len() == 64 && sha.bytes().all(|b| b.is_ascii_hexdigit());
    (hex && name.ends_with(".pt")).then(|| (sha.to_ascii_lowercase(), len))
}

/// The `*.pt` files of a prompt cache directory, sorted by name; an error where there is none.
pub fn cache_files(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "pt"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!(
            "{}: no *.pt files (Fast-WAM's cache holds {{sha256}}.t5_len{{L}}.*.pt)",
            dir.display()
        );
    }
    Ok(files)
}

pub fn convert(dir: &Path, out: &Path, config: Option<&Path>) -> Result<()> {
    let fit = match config {
        Some(p) => {
            let cfg = wam_runtime::PipelineConfig::load(p)?;
            Some((cfg.hub.text_len as usize, cfg.hub.model.text_dim))
        }
        None => None,
    };
    let files = cache_files(dir)?;
    let mut tensors: Vec<(String, RawTensor<'static>)> = Vec::new();
    let mut width = None;
    let mut zeroed = 0usize;
    for f in &files {
        let file_name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some((sha, len)) = parse_name(&file_name) else {
            bail!(
                "{}: not named {{sha256}}.t5_len{{L}}.<model>.pt",
                f.display()
            );
        };
        let c = Checkpoint::open(f)?;
        let (Some(shape), Some(dtype), Some(bytes)) =
            (c.shape("context"), c.dtype("context"), c.bytes("context"))
        else {
            bail!(
                "{}: no `context` tensor (found: {:?})",
                f.display(),
                c.names()
            );
        };
        let shape = shape.to_vec();
        if shape.len() != 2 || shape[0] != len {
            bail!("{}: `context` has shape {shape:?}; the name says L = {len}: expected [{len}, text_dim]", f.display());
        }
        if !matches!(dtype, Dtype::F32 | Dtype::BF16 | Dtype::F16) {
            bail!(
                "{}: `context` has dtype {dtype}; expected F32, BF16 or F16",
                f.display()
            );
        }
        if *width.get_or_insert(shape[1]) != shape[1] {
            bail!(
                "{}: `context` is {} wide, the files before it {}",
                f.display(),
                shape[1],
                width.unwrap_or(0)
            );
        }
        if let Some((text_len, text_dim)) = fit {
            if len > text_len || shape[1] != text_dim {
                bail!(
                    "{}: [{len}, {}] does not fit the hub of {} (text_len {text_len}, text_dim {text_dim})",
                    f.display(),
                    shape[1],
                    config.map(|p| p.display().to_string()).unwrap_or_default()
                );
            }
        }
        let (mshape, mask) = c.bools_any_shape("mask")?;
        if mshape != [len] {
            bail!(
                "{}: `mask` has shape {mshape:?}, expected [{len}]",
                f.display()
            );
        }
        let row = bytes.len() / len.max(1);
        let mut owned = bytes.to_vec();
        for (r, keep) in mask.iter().enumerate() {
            if !keep {
                owned[r * row..(r + 1) * row].fill(0);
                zeroed += 1;
            }
        }
        tensors.push((
            sha,
            RawTensor {
                dtype: dtype.clone(),
                shape,
                bytes: std::borrow::Cow::Owned(owned),
            },
        ));
    }
    println!(
        "read {} prompt files from {} ({zeroed} masked rows zeroed)",
        files.len(),
        dir.display()
    );
    super::save_written(out, &tensors)
}

#[cfg(test)]
mod tests {
    #[test]
    fn cache_file_names_give_their_sha_and_length() {
        let sha = "2376ca802337eaec665c246fd7b15bd5db47355d751bc7f021b13f8a4bb8ad5f";
        assert_eq!(
            super::parse_name(&format!("{sha}.t5_len128.wan22ti2v5b.pt")),
            Some((sha.to_string(), 128))
        );
        assert_eq!(super::parse_name("abc.t5_len5.x.pt"), None);
        assert_eq!(super::parse_name(&format!("{sha}.len5.pt")), None);
    }
}
