//! The hub's end of the text encoder's channels (`shm_types::prompt`): it asks for the prompts
//! it has no context for and takes the answers in. It never waits on the encoder: a request that
//! is still pending a second later is sent again (the encoder may have restarted, or its queue
//! may have given the request up), and an answer is taken whenever the hub looks.

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::Node;
use shm_types::prompt::{PromptEmbeddingHeader, PromptRequest, PROMPT_ENCODED};
use shm_types::qos::{self, ChannelError, ChannelQos, Ipc};
use shm_types::{FrameHeader, ServiceNames, ABI_VERSION, PROMPT_TEXT_MAX};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long a request waits for its answer before it is sent again.
pub const RESEND_AFTER: Duration = Duration::from_secs(1);
/// Prompts asked for at once; asking for one more gives the oldest up.
const MAX_PENDING: usize = 16;

/// One prompt asked for and not answered yet.
struct Pending {
    request: PromptRequest,
    text: Vec<u8>,
    sent: Instant,
}

/// What the text encoder answered.
pub enum Answer {
    /// The prompt's real tokens' rows, `[tokens, text_dim]`; `t_request` is when the hub first
    /// asked.
    Encoded {
        sha256: [u8; 32],
        rows: Vec<f32>,
        t_request: u64,
    },
    /// The encoder cannot encode it; `message` says why.
    Refused { sha256: [u8; 32], message: String },
}

/// The two channels and the prompts pending on them.
pub struct TextEncoderLink {
    requests: Publisher<Ipc, [u8], PromptRequest>,
    request_notifier: Notifier<Ipc>,
    answers: Subscriber<Ipc, [f32], PromptEmbeddingHeader>,
    pending: Vec<Pending>,
    request_seq: u64,
    text_dim: usize,
    text_len: usize,
}

impl TextEncoderLink {
    /// Opens both channels under `names`; answers must be `text_len` rows of `text_dim` at most.
    pub fn open(
        node: &Node<Ipc>,
        names: &ServiceNames,
        text_len: usize,
        text_dim: usize,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, ChannelError> {
        let qos = ChannelQos::text();
        let requests = qos::open_channel::<u8, PromptRequest>(node, &names.text_requests(), &qos)?;
        let answers =
            qos::open_channel::<f32, PromptEmbeddingHeader>(node, &names.text_embeddings(), &qos)?;
        Ok(Self {
            requests: qos::publisher(
                &requests,
                &names.text_requests(),
                PROMPT_TEXT_MAX,
                &qos,
                stop,
            )?,
            request_notifier: qos::notifier(node, &names.text_requests())?,
            answers: qos::subscriber(&answers, &names.text_embeddings(), &qos)?,
            pending: Vec::with_capacity(MAX_PENDING),
            request_seq: 0,
            text_dim,
            text_len,
        })
    }

    pub fn is_pending(&self, sha256: &[u8; 32]) -> bool {
        self.pending
            .iter()
            .any(|p| &p.request.prompt_sha256 == sha256)
    }

    /// Asks for the prompt of `frame` (once: a prompt already pending is left to
    /// [`Self::resend_due`]).
    pub fn request(&mut self, frame: &FrameHeader) {
        if self.is_pending(&frame.prompt_sha256) {
            return;
        }
        let n = (frame.prompt_len as usize).min(PROMPT_TEXT_MAX);
        self.request_text(
            frame.prompt_sha256,
            &frame.prompt_text[..n],
            frame.prompt_truncated != 0,
        );
    }

    /// Asks for a prompt given as its text (`truncated`: the text is the prompt's first bytes).
    /// An empty text is not asked for: the hub refuses a frame without a prompt itself.
    pub fn request_text(&mut self, sha256: [u8; 32], text: &[u8], truncated: bool) {
        if text.is_empty() || self.is_pending(&sha256) {
            return;
        }
        if self.pending.len() >= MAX_PENDING {
            let given_up = self.pending.remove(0);
            tracing::warn!(
                sha256 = shm_types::abi::sha256_hex(&given_up.request.prompt_sha256),
                "more than {MAX_PENDING} prompts pending at once: the oldest is given up (a frame that asks for it again asks again)"
            );
        }
        let request = PromptRequest {
            abi_version: ABI_VERSION,
            text_truncated: u32::from(truncated),
            request_seq: self.request_seq,
            t_request_ns: wam_runtime::monotonic_ns(),
            prompt_sha256: sha256,
        };
        self.request_seq += 1;
        let p = Pending {
            request,
            text: text.to_vec(),
            sent: Instant::now(),
        };
        self.send(&p);
        self.pending.push(p);
    }

    /// Sends again every request pending for longer than [`RESEND_AFTER`].
    pub fn resend_due(&mut self) {
        for i in 0..self.pending.len() {
            if self.pending[i].sent.elapsed() >= RESEND_AFTER {
                self.pending[i].sent = Instant::now();
                self.send(&self.pending[i]);
            }
        }
    }

    fn send(&self, p: &Pending) {
        // The text is copied into the loaned sample: a request carries at most
        // PROMPT_TEXT_MAX bytes, once per new prompt (never none: see `request_text`).
        let mut sample = match self.requests.loan_slice(p.text.len()) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("cannot loan a prompt request: {e:?}");
                return;
            }
        };
        *sample.user_header_mut() = p.request;
        sample.payload_mut().copy_from_slice(&p.text);
        if let Err(e) = sample.send() {
            tracing::warn!("cannot send a prompt request: {e:?}");
            return;
        }
        if let Err(e) = self.request_notifier.notify() {
            tracing::warn!("cannot wake the text encoder: {e:?}");
        }
    }

    /// Takes every answer that arrived, each to `take` (answers to prompts no longer pending are
    /// taken too: a prompt given up may still be asked for again).
    pub fn take_answers(&mut self, mut take: impl FnMut(Answer)) {
        loop {
            let sample = match self.answers.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!("cannot receive a prompt's embedding: {e:?}");
                    return;
                }
            };
            let h = *sample.user_header();
            let sha256 = h.prompt_sha256;
            let t_request = self
                .pending
                .iter()
                .find(|p| p.request.prompt_sha256 == sha256)
                .map_or(h.t_request_ns, |p| p.request.t_request_ns);
            self.pending.retain(|p| p.request.prompt_sha256 != sha256);
            let (tokens, dim) = (h.tokens as usize, h.dim as usize);
            let answer = if h.abi_version != ABI_VERSION {
                Answer::Refused {
                    sha256,
                    message: format!(
                        "the text encoder speaks ABI version {}, the hub {ABI_VERSION}",
                        h.abi_version
                    ),
                }
            } else if h.status != PROMPT_ENCODED {
                Answer::Refused {
                    sha256,
                    message: h.message().to_string(),
                }
            } else if dim != self.text_dim
                || tokens > self.text_len
                || sample.payload().len() < tokens * dim
            {
                Answer::Refused {
                    sha256,
                    message: format!(
                        "the text encoder answered {tokens} rows of {dim} values ({} sent); the hub's context is at most {} rows of {}",
                        sample.payload().len(),
                        self.text_len,
                        self.text_dim
                    ),
                }
            } else {
                Answer::Encoded {
                    sha256,
                    rows: sample.payload()[..tokens * dim].to_vec(),
                    t_request,
                }
            };
            drop(sample);
            take(answer);
        }
    }
}
