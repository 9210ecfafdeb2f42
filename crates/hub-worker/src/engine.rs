//! The hub's KV sources behind one call: fill a loaned sample from a frame.

use crate::prompts::{sha_hex, PromptBook, PromptError};
use crate::synthetic::synthetic_kv;
use crate::wan::{HubError, PromptContext, WanHub};
use shm_types::abi::bytes_as_f32;
use shm_types::FrameHeader;
use std::collections::VecDeque;
use std::mem::MaybeUninit;

/// Prompts whose context (raw rows and every block's cross K/V) stays cached.
pub const PROMPT_CACHE: usize = 4;

/// Filling one KV sample failed: the frame is refused, the hub goes on.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Prompt(#[from] PromptError),
    #[error(transparent)]
    Model(#[from] HubError),
    #[error("frame {seq}: the latent payload is not a whole, aligned number of f32 values")]
    Latent { seq: u64 },
}

/// Where the hub's KV comes from.
pub enum KvEngine {
    /// The integrity pattern of [`crate::synthetic`].
    Synthetic,
    /// The Wan2.2 DiT.
    Model(Box<ModelEngine>),
}

/// The model with its prompt book and the contexts of recent prompts.
pub struct ModelEngine {
    pub hub: WanHub,
    pub book: PromptBook,
    cache: VecDeque<PromptContext>,
}

impl ModelEngine {
    pub fn new(hub: WanHub, book: PromptBook) -> Self {
        Self {
            hub,
            book,
            cache: VecDeque::with_capacity(PROMPT_CACHE),
        }
    }
}

/// The cached context of a prompt, computing (and caching) it on first use.
fn context<'c>(
    hub: &WanHub,
    book: &PromptBook,
    cache: &'c mut VecDeque<PromptContext>,
    frame: &FrameHeader,
) -> Result<&'c mut PromptContext, EngineError> {
    let sha = frame.prompt_sha256;
    if let Some(i) = cache.iter().position(|c| c.sha256 == sha) {
        return Ok(&mut cache[i]);
    }
    let rows = book.embedding(frame.prompt_text(), &sha)?;
    let ctx = hub.prepare_prompt(sha, rows)?;
    tracing::info!(
        prompt = frame.prompt_text(),
        sha256 = sha_hex(&sha),
        "cached a new prompt context{}",
        if book.is_derived() {
            " (embedding derived from the prompt's hash: no prompts file)"
        } else {
            ""
        }
    );
    if cache.len() == PROMPT_CACHE {
        cache.pop_front();
    }
    cache.push_back(ctx);
    Ok(cache.back_mut().expect("just pushed"))
}

impl KvEngine {
    /// `kv_source` of the KV header: 0 synthetic, 1 model.
    pub fn source_id(&self) -> u32 {
        match self {
            Self::Synthetic => 0,
            Self::Model(_) => 1,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::Synthetic => "synthetic",
            Self::Model(_) => "model (Wan2.2 DiT)",
        }
    }

    /// Fills `out` for `frame`. On `Ok`, every element of `out` has been written.
    pub fn fill(
        &mut self,
        frame: &FrameHeader,
        payload: &[u8],
        out: &mut [MaybeUninit<f32>],
    ) -> Result<(), EngineError> {
        match self {
            Self::Synthetic => {
                let f = synthetic_kv(frame.seq);
                for (i, v) in out.iter_mut().enumerate() {
                    v.write(f(i));
                }
                Ok(())
            }
            Self::Model(m) => {
                let latent = bytes_as_f32(payload).ok_or(EngineError::Latent { seq: frame.seq })?;
                let proprio = frame.proprio();
                // SAFETY: `out` lies in an iceoryx2 shared-memory segment: memory the OS handed out
                // zero-filled and that only ever holds f32 values, so every element is an
                // initialized f32 (any bit pattern is valid). The model writes every element
                // (all layers' K and V, then the whole context section) before returning Ok.
                let kv: &mut [f32] =
                    unsafe { &mut *(out as *mut [MaybeUninit<f32>] as *mut [f32]) };
                let ModelEngine { hub, book, cache } = &mut **m;
                let ctx = context(hub, book, cache, frame)?;
                hub.forward(latent, proprio, ctx, kv)?;
                Ok(())
            }
        }
    }
}

/// Loading the model source failed.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Weights(#[from] dit::WeightError),
    #[error(transparent)]
    Model(#[from] HubError),
    #[error(transparent)]
    Prompt(#[from] PromptError),
}

/// The model source of a pipeline's hub: weights from `[hub] weights` or seeded, prompts from
/// `[hub] prompts` or derived, `threads` compute threads.
pub fn load_model(
    cfg: &wam_runtime::PipelineConfig,
    threads: usize,
) -> Result<ModelEngine, LoadError> {
    let h = &cfg.hub;
    let latent = cfg.frames.latent_size.map(|d| d as usize);
    let hub = match &h.weights {
        Some(p) => {
            let mut f = dit::SafetensorsFile::open(p)?;
            tracing::info!("hub weights: {}", p.display());
            WanHub::load(&mut f, &h.model, latent, h.text_len as usize, threads)?
        }
        None => {
            tracing::info!(seed = h.seed, "hub weights: none given ([hub] weights): seeded-random init (PyTorch's default Linear init)");
            WanHub::load(
                &mut dit::Seeded::new(h.seed),
                &h.model,
                latent,
                h.text_len as usize,
                threads,
            )?
        }
    };
    let book = PromptBook::open(h.prompts.as_deref(), h.text_len as usize, h.model.text_dim)?;
    if book.is_derived() {
        tracing::info!(
            "prompt embeddings: none given ([hub] prompts): derived from each prompt's sha256"
        );
    }
    Ok(ModelEngine::new(hub, book))
}
