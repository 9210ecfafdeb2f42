//! Prompt embeddings: Fast-WAM deployments cache one `[L_t, text_dim]` UMT5 embedding per prompt,
//! keyed by the hex sha256 of the prompt string. Without a file, a deterministic stand-in is
//! derived from the prompt's hash so that the demo runs (and says so in the log).

use checkpoint::{Checkpoint, WeightError};
use std::path::{Path, PathBuf};

/// Looking up a prompt failed.
#[derive(Debug, thiserror::Error)]
pub enum PromptError {
    /// The prompts file cannot be read.
    #[error(transparent)]
    File(#[from] WeightError),
    /// The prompts file has no embedding for the frame's prompt, and the pipeline has no
    /// `[text_encoder]` to encode it.
    #[error("unknown prompt {prompt:?} (sha256 {sha}): {file} has no tensor of that name, and the pipeline has no [text_encoder] to encode it; add a [text_encoder] table (the hub then encodes new tasks while it runs), encode the task offline (`wamctl prompt encode \"TASK\" --config P --out DIR`, then `wamctl convert prompts` over the cache {file} was made from), or send a known prompt")]
    Unknown {
        prompt: String,
        sha: String,
        file: PathBuf,
    },
    /// The text encoder refused the frame's prompt.
    #[error("prompt {prompt:?} (sha256 {sha}): the text encoder refused it: {message}")]
    Refused {
        prompt: String,
        sha: String,
        message: String,
    },
    /// The hub has no prompt yet, and the text encoder did not answer in time.
    #[error("prompt {prompt:?} (sha256 {sha}): no answer from the text encoder within {waited_s} s, and no earlier prompt to go on with (see logs/text-encoder.log)")]
    NotReady {
        prompt: String,
        sha: String,
        waited_s: f64,
    },
    /// A frame without a prompt, where prompts are encoded from their text.
    #[error("the frame carries no prompt: send its task (`[producer] task`, `WamClient.send(..., task=...)`)")]
    Empty,
    /// An embedding of the wrong shape for the hub's text context.
    #[error("prompt embedding {sha} in {file} has shape {found:?}; expected [L_t <= {text_len}, {text_dim}]")]
    Shape {
        sha: String,
        file: PathBuf,
        found: Vec<usize>,
        text_len: usize,
        text_dim: usize,
    },
}

/// Where prompt embeddings come from.
pub struct PromptBook {
    file: Option<(PathBuf, Checkpoint)>,
    text_len: usize,
    text_dim: usize,
}

pub use shm_types::abi::sha256_hex as sha_hex;

impl PromptBook {
    /// With a file: look prompts up there; without: derive them from the hash.
    pub fn open(
        file: Option<&Path>,
        text_len: usize,
        text_dim: usize,
    ) -> Result<Self, PromptError> {
        let file = match file {
            None => None,
            Some(p) => Some((p.to_path_buf(), Checkpoint::open(p)?)),
        };
        Ok(Self {
            file,
            text_len,
            text_dim,
        })
    }

    pub fn is_derived(&self) -> bool {
        self.file.is_none()
    }

    /// Whether the prompts file holds an embedding named by `sha`.
    pub fn has(&self, sha: &[u8; 32]) -> bool {
        self.file
            .as_ref()
            .is_some_and(|(_, f)| f.shape(&sha_hex(sha)).is_some())
    }

    /// The `[text_len, text_dim]` rows of a prompt; shorter embeddings are padded with zero rows
    /// (as Fast-WAM pads its 128 UMT5 tokens).
    pub fn embedding(&self, prompt: &str, sha: &[u8; 32]) -> Result<Vec<f32>, PromptError> {
        let hex = sha_hex(sha);
        let (lt, td) = (self.text_len, self.text_dim);
        match &self.file {
            None => {
                let mut rng = checkpoint::Seeded::new(0).rng(&hex);
                Ok((0..lt * td)
                    .map(|_| (rng.next_normal() * 0.5) as f32)
                    .collect())
            }
            Some((path, f)) => {
                let Some(shape) = f.shape(&hex) else {
                    return Err(PromptError::Unknown {
                        prompt: prompt.to_string(),
                        sha: hex,
                        file: path.clone(),
                    });
                };
                if shape.len() != 2 || shape[0] > lt || shape[1] != td {
                    return Err(PromptError::Shape {
                        sha: hex,
                        file: path.clone(),
                        found: shape.to_vec(),
                        text_len: lt,
                        text_dim: td,
                    });
                }
                let (_, mut rows) = f.tensor_any_shape(&hex)?;
                rows.resize(lt * td, 0.0);
                Ok(rows)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sha(s: &str) -> [u8; 32] {
        let mut h = shm_types::FrameHeader::default();
        h.set_prompt(s);
        h.prompt_sha256
    }

    #[test]
    fn file_prompts_are_padded_and_unknown_ones_named() {
        let dir = std::env::temp_dir().join(format!("prompts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("prompts.safetensors");
        let known = sha("pick up the bowl");
        checkpoint::weights::save_safetensors(
            &p,
            &[(
                sha_hex(&known),
                vec![2, 3],
                vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            )],
            false,
            None,
        )
        .unwrap();
        let book = PromptBook::open(Some(&p), 4, 3).unwrap();
        let rows = book.embedding("pick up the bowl", &known).unwrap();
        assert_eq!(
            rows,
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        );
        let e = book
            .embedding("open the drawer", &sha("open the drawer"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"open the drawer\"") && e.contains("prompts.safetensors"),
            "{e}"
        );
        // Longer than text_len: refused with the shape.
        let short = PromptBook::open(Some(&p), 1, 3).unwrap();
        assert!(matches!(
            short.embedding("pick up the bowl", &known),
            Err(PromptError::Shape { .. })
        ));
        // Without a file: deterministic per prompt.
        let derived = PromptBook::open(None, 4, 3).unwrap();
        assert_eq!(
            derived.embedding("a", &sha("a")).unwrap(),
            derived.embedding("a", &sha("a")).unwrap()
        );
        assert_ne!(
            derived.embedding("a", &sha("a")).unwrap(),
            derived.embedding("b", &sha("b")).unwrap()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
