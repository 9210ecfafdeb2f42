//! Which prompt context a frame is computed with: the hub's bounded cache of recent prompts'
//! contexts (`[hub] prompt_cache`), filled from the prompts file, the prompt's hash (no prompts
//! at all: the demo), or, with `[text_encoder]`, the text encoder process.
//!
//! With the text encoder, a frame whose prompt is not cached is never held up by it: its prompt
//! is asked for ([`crate::text`]) and the frame is computed with the prompt of the frame before
//! it, flagged `FRAME_PROMPT_PENDING` and counted (`prompt.previous`). The first frame on the new
//! prompt is the first one computed after its answer came in: within the encode time plus one
//! frame period of the switch. Only a hub with no prompt at all yet (its first frame) waits for
//! the answer, up to `[pipeline] ready_timeout_s`.
//!
//! Prompts are numbered 1, 2, ... in the order their contexts became ready in this hub start
//! (`KvHeader::prompt_seq`): a prompt evicted and computed again gets a new number.

use crate::engine::EngineError;
use crate::prompts::{sha_hex, PromptBook, PromptError};
use crate::text::{Answer, TextEncoderLink};
use models::wan::{PromptContext, WanHub};
use shm_types::FrameHeader;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// A cached context and its number.
pub struct CachedPrompt {
    pub seq: u64,
    pub ctx: PromptContext,
}

/// The prompt a frame was computed with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UsedPrompt {
    pub seq: u64,
    pub sha256: [u8; 32],
    /// The frame's own prompt is being encoded: this is the previous frame's.
    pub pending: bool,
}

/// What the text encoder's prompts did, over the hub start (warm-up frames included).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PromptCounts {
    pub encoded: u64,
    pub refused: u64,
    /// Frames computed with the previous prompt while theirs was encoded.
    pub previous: u64,
}

/// Prompts refused by the encoder that are remembered (a frame asking for one is refused at once).
const REMEMBERED_REFUSALS: usize = 16;

/// The text encoder's side of the cache.
pub struct Online {
    link: TextEncoderLink,
    refused: VecDeque<([u8; 32], String)>,
    /// How long a hub without any prompt waits for its first.
    first_wait: Duration,
    pub counts: PromptCounts,
    /// Request → context ready, of the prompts that became ready since the caller last took
    /// them (the hop `text.ready`).
    pub ready: Vec<(u64, u64)>,
    /// Frames served on the previous prompt since a prompt last became ready (logged then).
    since_ready: u64,
}

impl Online {
    pub fn new(link: TextEncoderLink, first_wait: Duration) -> Self {
        Self {
            link,
            refused: VecDeque::with_capacity(REMEMBERED_REFUSALS),
            first_wait,
            counts: PromptCounts::default(),
            ready: Vec::with_capacity(4),
            since_ready: 0,
        }
    }

    /// Asks for a prompt before any frame does (the producer's own).
    pub fn request_text(&mut self, prompt: &str) {
        let sha = shm_types::abi::prompt_sha256(prompt);
        let mut h = FrameHeader::default();
        h.set_prompt(prompt);
        self.link.request_text(
            sha,
            &h.prompt_text[..h.prompt_len as usize],
            h.prompt_truncated != 0,
        );
    }

    fn refusal(&self, sha: &[u8; 32]) -> Option<&str> {
        self.refused
            .iter()
            .find(|(s, _)| s == sha)
            .map(|(_, m)| m.as_str())
    }
}

/// The cache and where its contexts come from.
pub struct Prompts {
    book: PromptBook,
    cache: VecDeque<CachedPrompt>,
    capacity: usize,
    next_seq: u64,
    /// The prompt of the last frame computed.
    current: Option<[u8; 32]>,
    pub online: Option<Online>,
}

impl Prompts {
    /// `capacity`: how many prompts' contexts stay cached (`hub.prompt_cache`, at least 1).
    pub fn new(book: PromptBook, capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            book,
            cache: VecDeque::with_capacity(capacity),
            capacity,
            next_seq: 1,
            current: None,
            online: None,
        }
    }

    pub fn book(&self) -> &PromptBook {
        &self.book
    }

    /// The sha256 of every cached prompt, least recently used first.
    pub fn cached(&self) -> impl Iterator<Item = &[u8; 32]> {
        self.cache.iter().map(|c| &c.ctx.sha256)
    }

    /// The context `frame` is computed with (see the module's docs).
    pub fn select(
        &mut self,
        hub: &WanHub,
        frame: &FrameHeader,
    ) -> Result<(&mut PromptContext, UsedPrompt), EngineError> {
        self.take_answers(hub)?;
        let sha = frame.prompt_sha256;
        if let Some(i) = self.position(&sha) {
            return Ok(self.use_cached(i, false));
        }
        let from_file = self.book.has(&sha);
        if self.online.is_none() || from_file {
            let rows = self.book.embedding(frame.prompt_text(), &sha)?;
            let how = if self.book.is_derived() {
                " (embedding derived from the prompt's hash: no prompts file)"
            } else {
                " (from the prompts file)"
            };
            let i = self.insert(hub, sha, rows, frame.prompt_text(), how)?;
            return Ok(self.use_cached(i, false));
        }
        let refused = |message: &str| -> EngineError {
            PromptError::Refused {
                prompt: frame.prompt_text().to_string(),
                sha: sha_hex(&sha),
                message: message.to_string(),
            }
            .into()
        };
        let online = self.online.as_mut().expect("checked above");
        if let Some(message) = online.refusal(&sha) {
            return Err(refused(message));
        }
        if frame.prompt_len == 0 {
            return Err(PromptError::Empty.into());
        }
        let first_ask = !online.link.is_pending(&sha);
        online.link.request(frame);
        let first_wait = online.first_wait;
        if let Some(i) = self.current.and_then(|c| self.position(&c)) {
            let online = self.online.as_mut().expect("checked above");
            online.counts.previous += 1;
            online.since_ready += 1;
            if first_ask {
                tracing::info!(
                    prompt = frame.prompt_text(),
                    sha256 = sha_hex(&sha),
                    "a new prompt: asked the text encoder; frames go on with the previous prompt until it is ready"
                );
            }
            return Ok(self.use_cached(i, true));
        }
        // No prompt at all yet: this (first) frame waits for its own.
        let waited = Instant::now();
        let deadline = waited + first_wait;
        loop {
            self.take_answers(hub)?;
            if let Some(i) = self.position(&sha) {
                return Ok(self.use_cached(i, false));
            }
            let online = self.online.as_mut().expect("checked above");
            if let Some(message) = online.refusal(&sha) {
                return Err(refused(message));
            }
            if Instant::now() >= deadline {
                return Err(PromptError::NotReady {
                    prompt: frame.prompt_text().to_string(),
                    sha: sha_hex(&sha),
                    waited_s: waited.elapsed().as_secs_f64(),
                }
                .into());
            }
            online.link.resend_due();
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn position(&self, sha: &[u8; 32]) -> Option<usize> {
        self.cache.iter().position(|c| &c.ctx.sha256 == sha)
    }

    /// Moves entry `i` to the back (most recently used) and makes it the current prompt.
    /// Rotating the deque moves no context's buffers: nothing is allocated on a hit.
    fn use_cached(&mut self, i: usize, pending: bool) -> (&mut PromptContext, UsedPrompt) {
        if let Some(hit) = self.cache.remove(i) {
            self.cache.push_back(hit);
        }
        let c = self.cache.back_mut().expect("just pushed");
        if !pending {
            self.current = Some(c.ctx.sha256);
        }
        let used = UsedPrompt {
            seq: c.seq,
            sha256: c.ctx.sha256,
            pending,
        };
        (&mut c.ctx, used)
    }

    /// Computes a prompt's context from its rows and caches it (evicting the least recently
    /// used when full); returns its index.
    fn insert(
        &mut self,
        hub: &WanHub,
        sha: [u8; 32],
        rows: Vec<f32>,
        prompt: &str,
        how: &str,
    ) -> Result<usize, EngineError> {
        let ctx = hub.prepare_prompt(sha, rows)?;
        let seq = self.next_seq;
        self.next_seq += 1;
        tracing::info!(
            prompt,
            sha256 = sha_hex(&sha),
            prompt_seq = seq,
            "cached a new prompt context{how}"
        );
        if self.cache.len() >= self.capacity {
            self.cache.pop_front();
        }
        self.cache.push_back(CachedPrompt { seq, ctx });
        Ok(self.cache.len() - 1)
    }

    /// Takes in the text encoder's answers: each encoded prompt's context computed and cached,
    /// each refusal remembered; pending requests sent again when due.
    fn take_answers(&mut self, hub: &WanHub) -> Result<(), EngineError> {
        let Some(online) = self.online.as_mut() else {
            return Ok(());
        };
        let mut answers = Vec::new();
        online.link.take_answers(|a| answers.push(a));
        online.link.resend_due();
        for answer in answers {
            match answer {
                Answer::Encoded {
                    sha256,
                    mut rows,
                    t_request,
                } => {
                    rows.resize(hub.text_len * hub.cfg.text_dim, 0.0);
                    if self.position(&sha256).is_some() {
                        continue; // answered twice (a request sent again)
                    }
                    let i = self.insert(hub, sha256, rows, "", " (encoded by the text encoder)")?;
                    let seq = self.cache[i].seq;
                    let online = self.online.as_mut().expect("checked above");
                    let now = wam_runtime::monotonic_ns();
                    tracing::info!(
                        sha256 = sha_hex(&sha256),
                        prompt_seq = seq,
                        "prompt ready {:.1} ms after it was asked for; {} frames were served on the previous prompt meanwhile",
                        now.saturating_sub(t_request) as f64 / 1e6,
                        online.since_ready
                    );
                    online.since_ready = 0;
                    online.counts.encoded += 1;
                    online.ready.push((t_request, now));
                }
                Answer::Refused { sha256, message } => {
                    tracing::warn!(
                        sha256 = sha_hex(&sha256),
                        "the text encoder refused a prompt: {message}; frames that ask for it are refused"
                    );
                    let online = self.online.as_mut().expect("checked above");
                    online.counts.refused += 1;
                    if online.refused.len() >= REMEMBERED_REFUSALS {
                        online.refused.pop_front();
                    }
                    online.refused.push_back((sha256, message));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{load_model, ModelEngine};
    use shm_types::prompt::{PromptEmbeddingHeader, PromptRequest, PROMPT_REFUSED};
    use shm_types::qos::{self, ChannelQos};
    use shm_types::{KvValuesMut, ServiceNames};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    const TEXT_LEN: usize = 3;

    /// The rows the stand-in encoder answers for `prompt`: two tokens, distinct per prompt.
    fn rows_of(prompt: &[u8], dim: usize) -> Vec<f32> {
        (0..2 * dim)
            .map(|i| (prompt.len() * 100 + i) as f32 * 1e-3)
            .collect()
    }

    /// A text encoder on a thread of its own, over real iceoryx2 channels: it answers every
    /// request with [`rows_of`] its text, and refuses the prompt "bad".
    fn stand_in_encoder(names: ServiceNames, dim: usize, stop: Arc<AtomicBool>) {
        let node = wam_runtime::process::create_node("stand-in-text-encoder").unwrap();
        let qos = ChannelQos::text();
        let req =
            qos::open_channel::<u8, PromptRequest>(&node, &names.text_requests(), &qos).unwrap();
        let requests = qos::subscriber(&req, &names.text_requests(), &qos).unwrap();
        let ans =
            qos::open_channel::<f32, PromptEmbeddingHeader>(&node, &names.text_embeddings(), &qos)
                .unwrap();
        let answers = qos::publisher(
            &ans,
            &names.text_embeddings(),
            TEXT_LEN * dim,
            &qos,
            stop.clone(),
        )
        .unwrap();
        while !stop.load(Ordering::Relaxed) {
            while let Some(s) = requests.receive().unwrap() {
                let text = s.payload().to_vec();
                let mut h = PromptEmbeddingHeader {
                    prompt_sha256: s.user_header().prompt_sha256,
                    t_request_ns: s.user_header().t_request_ns,
                    dim: dim as u32,
                    ..PromptEmbeddingHeader::default()
                };
                let rows = if text == b"bad" {
                    h.status = PROMPT_REFUSED;
                    h.set_message("a prompt this encoder refuses");
                    vec![0.0]
                } else {
                    h.tokens = 2;
                    h.total_tokens = 2;
                    rows_of(&text, dim)
                };
                let mut out = answers.loan_slice(rows.len()).unwrap();
                out.payload_mut().copy_from_slice(&rows);
                *out.user_header_mut() = h;
                out.send().unwrap();
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn frame(prompt: &str) -> FrameHeader {
        let mut h = FrameHeader::default();
        h.set_prompt(prompt);
        h.proprio_len = 3;
        h
    }

    /// Fills one KV of `prompt`; returns the prompt used and the KV's context section.
    fn fill(m: &mut ModelEngine, prompt: &str) -> Result<(UsedPrompt, Vec<f32>), String> {
        let layout = m.hub.layout();
        let latent = vec![0.1f32; 64];
        // SAFETY: viewing initialized f32s as bytes is always valid.
        let bytes = unsafe { std::slice::from_raw_parts(latent.as_ptr().cast::<u8>(), 256) };
        let mut kv = vec![0.0f32; layout.total_len()];
        let filled = crate::engine::fill_model(m, &frame(prompt), bytes, KvValuesMut::F32(&mut kv))
            .map_err(|e| e.to_string())?;
        Ok((
            filled.prompt.expect("a prompt"),
            kv[layout.context()].to_vec(),
        ))
    }

    /// The hub's side of online prompts against a stand-in encoder: the first prompt is waited
    /// for; a new one is asked for while frames go on with the previous one (flagged, counted),
    /// then used from a later frame with the encoder's rows; a refused prompt and an empty one
    /// are refused, naming why.
    #[test]
    fn a_new_prompt_is_encoded_aside_while_frames_go_on_with_the_previous_one() {
        let text = "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[frames]\nlatent_size = [1, 4, 4]\n[heads.c]\nkind = \"checksum\"\n";
        let cfg =
            wam_runtime::PipelineConfig::parse(text, std::path::Path::new("online.toml")).unwrap();
        let dim = cfg.hub.model.text_dim;
        let names = ServiceNames::new(&format!("prompt-cache-{}", std::process::id())).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let node = wam_runtime::process::create_node("prompt-cache-test").unwrap();
        let mut m = load_model(&cfg, 1).unwrap();
        let link = TextEncoderLink::open(&node, &names, TEXT_LEN, dim, stop.clone()).unwrap();
        m.prompts.online = Some(Online::new(link, Duration::from_secs(20)));
        let encoder = {
            let (names, stop) = (names.clone(), stop.clone());
            std::thread::spawn(move || stand_in_encoder(names, dim, stop))
        };
        let padded = |prompt: &str| {
            let mut r = rows_of(prompt.as_bytes(), dim);
            r.resize(TEXT_LEN * dim, 0.0);
            r
        };
        // The first prompt: waited for, then numbered 1, its rows in the context section.
        let (used, context) = fill(&mut m, "pick up the bowl").unwrap();
        assert_eq!((used.seq, used.pending), (1, false));
        assert_eq!(&context[..TEXT_LEN * dim], &padded("pick up the bowl")[..]);
        // A new prompt: the frame goes on with the previous one, flagged.
        let (used, context) = fill(&mut m, "open the top drawer").unwrap();
        assert_eq!((used.seq, used.pending), (1, true));
        assert_eq!(used.sha256, frame("pick up the bowl").prompt_sha256);
        assert_eq!(&context[..TEXT_LEN * dim], &padded("pick up the bowl")[..]);
        // Once answered, a later frame uses it.
        let deadline = Instant::now() + Duration::from_secs(20);
        let (used, context) = loop {
            let (used, context) = fill(&mut m, "open the top drawer").unwrap();
            if !used.pending || Instant::now() > deadline {
                break (used, context);
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!((used.seq, used.pending), (2, false));
        assert_eq!(
            &context[..TEXT_LEN * dim],
            &padded("open the top drawer")[..]
        );
        let counts = m.prompts.online.as_ref().unwrap().counts;
        assert_eq!(counts.encoded, 2);
        assert!(counts.previous >= 1, "{counts:?}");
        // A prompt the encoder refuses: once its refusal is in, its frames are refused.
        let deadline = Instant::now() + Duration::from_secs(20);
        let refusal = loop {
            match fill(&mut m, "bad") {
                Err(e) => break e,
                Ok((used, _)) => {
                    assert!(used.pending && used.seq == 2, "{used:?}");
                    assert!(Instant::now() < deadline, "no refusal came");
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        };
        assert!(
            refusal.contains("\"bad\"") && refusal.contains("a prompt this encoder refuses"),
            "{refusal}"
        );
        assert_eq!(m.prompts.online.as_ref().unwrap().counts.refused, 1);
        // The previous prompt still serves; an empty one is refused by the hub itself.
        assert_eq!(fill(&mut m, "open the top drawer").unwrap().0.seq, 2);
        let empty = fill(&mut m, "").unwrap_err();
        assert!(empty.contains("no prompt"), "{empty}");
        stop.store(true, Ordering::Relaxed);
        encoder.join().unwrap();
    }
}
