//! `text-encoder serve`: the pipeline's text encoder (`[text_encoder]`), started and supervised
//! by `wamctl run`. It loads the tokenizer and UMT5 once, then answers every prompt the hub asks
//! for on `<ns>/text/requests` with its text context on `<ns>/text/embeddings`
//! (`shm_types::prompt`), timing each as the hop `text.encode`. The hub never loads the encoder;
//! it goes on with its previous prompt until the answer is there.
//!
//! The rows are rounded to bf16, the dtype of Fast-WAM's prompt cache, so that a prompt encoded
//! here gives the hub the same context, bit for bit, as the same prompt written by `wamctl prompt
//! encode` and read back through `wamctl convert prompts`.
//!
//! A prompt it cannot encode (empty, not UTF-8, cut by the frame too short to be exact:
//! [`PromptEncoder::embed_cut`]) is answered with a refusal naming the problem; the process goes
//! on. The last few answers are kept, so that a request the hub sends again (it re-sends what is
//! pending once a second, e.g. after this process restarted) is answered without encoding twice.

use crate::prompt::{PromptEmbedding, PromptEncoder, PromptError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use shm_types::abi::sha256_hex;
use shm_types::prompt::{PromptEmbeddingHeader, PromptRequest, PROMPT_ENCODED, PROMPT_REFUSED};
use shm_types::qos::{self, ChannelError, ChannelQos, Ipc};
use shm_types::ABI_VERSION;
use std::collections::VecDeque;
use std::time::{Duration, Instant};
use wam_runtime::wait::{serve_loop, LoopError, Step};
use wam_runtime::worker::StartError;
use wam_runtime::{monotonic_ns, process, HopId, ServeArgs, Telemetry, Wakeup};

/// The text encoder failed to start or to serve.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Loading the pipeline, the signal handlers, pinning or the node failed.
    #[error(transparent)]
    Start(#[from] StartError),
    /// The pipeline has no `[text_encoder]` table.
    #[error("{config} has no [text_encoder] table: there is nothing to encode with")]
    NoTable { config: String },
    /// The tokenizer or the weights could not be loaded.
    #[error("cannot load the text encoder")]
    Load(#[source] PromptError),
    /// A channel or event service could not be opened.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// The latency logs or the ready marker could not be written to the run directory.
    #[error(transparent)]
    RunDir(#[from] std::io::Error),
    /// The WaitSet could not be set up.
    #[error("{0}")]
    Wait(String),
}

/// Answers kept for requests sent again.
const KEPT_ANSWERS: usize = 8;

/// Serves prompts until SIGINT/SIGTERM, then writes the counters.
pub fn serve(args: &ServeArgs) -> Result<(), ServeError> {
    let worker = args.start("text-encoder", |cfg| {
        cfg.text_encoder.as_ref().and_then(|t| t.cores.clone())
    })?;
    let te = worker
        .cfg
        .text_encoder
        .clone()
        .ok_or_else(|| ServeError::NoTable {
            config: args.config.display().to_string(),
        })?;
    let threads = te
        .threads
        .or_else(|| args.cores.as_ref().map(Vec::len))
        .or_else(|| te.cores.as_ref().map(Vec::len))
        .unwrap_or_else(|| process::available_cores().len());
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build_global();
    let loading = Instant::now();
    let encoder = PromptEncoder::load(&te).map_err(ServeError::Load)?;
    let (node, names) = (&worker.node, &worker.names);
    let qos = ChannelQos::text();
    let requests = qos::open_channel::<u8, PromptRequest>(node, &names.text_requests(), &qos)?;
    let request_sub = qos::subscriber(&requests, &names.text_requests(), &qos)?;
    let request_listener = qos::listener(node, &names.text_requests())?;
    let answers =
        qos::open_channel::<f32, PromptEmbeddingHeader>(node, &names.text_embeddings(), &qos)?;
    let model = encoder.model().clone();
    let answer_pub = qos::publisher(
        &answers,
        &names.text_embeddings(),
        model.text_len * model.dim,
        &qos,
        worker.stop.shared(),
    )?;
    let answer_notifier = qos::notifier(node, &names.text_embeddings())?;
    let mut tm = Telemetry::new(Some(&worker.run_dir), "text-encoder")?;
    let hop = tm.hops.hop("text.encode");
    tracing::info!(
        namespace = names.namespace(),
        layers = model.num_layers,
        dim = model.dim,
        text_len = model.text_len,
        precision = ?te.precision,
        threads,
        "text encoder ready ({:.2} s to load)",
        loading.elapsed().as_secs_f64()
    );
    process::mark_ready(&worker.run_dir, "text-encoder")?;
    let mut server = Server {
        encoder,
        answer_pub,
        answer_notifier,
        kept: VecDeque::with_capacity(KEPT_ANSWERS),
        hop,
    };
    let result = serve_loop(
        &[&request_listener],
        Wakeup::Waitset,
        &worker.stop,
        || -> Result<Step, ServeError> {
            tm.tick();
            server.drain(&request_sub, &mut tm)?;
            Ok(Step::Wait(Duration::from_millis(200)))
        },
    );
    let result = match result {
        Ok(()) => Ok(()),
        Err(LoopError::WaitSet(e)) => Err(ServeError::Wait(e)),
        Err(LoopError::Step(e)) => Err(e),
    };
    tm.finish(result.as_ref().err().map(|e| process::error_line(e)));
    tracing::info!(
        encoded = tm.stats.published,
        refused = tm.stats.rejected,
        "text encoder stopped"
    );
    result
}

/// One answer: its header and rows.
struct Answer {
    header: PromptEmbeddingHeader,
    rows: Vec<f32>,
}

struct Server {
    encoder: PromptEncoder,
    answer_pub: Publisher<Ipc, [f32], PromptEmbeddingHeader>,
    answer_notifier: Notifier<Ipc>,
    /// The last answers, oldest first.
    kept: VecDeque<Answer>,
    hop: HopId,
}

impl Server {
    /// Answers every queued request.
    fn drain(
        &mut self,
        requests: &Subscriber<Ipc, [u8], PromptRequest>,
        tm: &mut Telemetry,
    ) -> Result<(), ServeError> {
        loop {
            let sample = match requests.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(()),
                Err(e) => {
                    tracing::warn!("cannot receive a prompt request: {e:?}");
                    return Ok(());
                }
            };
            let request = *sample.user_header();
            let text = std::str::from_utf8(sample.payload()).map(str::to_string);
            drop(sample);
            tm.stats.received += 1;
            let kept = self
                .kept
                .iter()
                .position(|a| a.header.prompt_sha256 == request.prompt_sha256);
            let answer = match kept {
                Some(i) => {
                    let mut a = self.kept.remove(i).expect("position is in range");
                    a.header.request_seq = request.request_seq;
                    a
                }
                None => {
                    let answer = self.encode(&request, text, tm);
                    if answer.header.status == PROMPT_ENCODED {
                        tm.stats.published += 1;
                    } else {
                        tm.stats.rejected += 1;
                    }
                    answer
                }
            };
            self.publish(&answer);
            if self.kept.len() >= KEPT_ANSWERS {
                self.kept.pop_front();
            }
            self.kept.push_back(answer);
        }
    }

    /// Tokenizes and encodes one request's prompt, or says why not.
    fn encode(
        &mut self,
        request: &PromptRequest,
        text: Result<String, std::str::Utf8Error>,
        tm: &mut Telemetry,
    ) -> Answer {
        let sha = sha256_hex(&request.prompt_sha256);
        let t_start = monotonic_ns();
        let encoded = match &text {
            Err(e) => Err(format!("the prompt is not UTF-8 ({e})")),
            Ok(t) if request.text_truncated != 0 => {
                self.encoder.embed_cut(t).map_err(|e| e.to_string())
            }
            Ok(t) => self.encoder.embed(t).map_err(|e| e.to_string()),
        };
        let t_end = monotonic_ns();
        let mut header = PromptEmbeddingHeader {
            abi_version: ABI_VERSION,
            request_seq: request.request_seq,
            t_request_ns: request.t_request_ns,
            t_encode_start_ns: t_start,
            t_encode_end_ns: t_end,
            prompt_sha256: request.prompt_sha256,
            dim: self.encoder.model().dim as u32,
            ..PromptEmbeddingHeader::default()
        };
        let shown = text.as_deref().unwrap_or("<not UTF-8>");
        match encoded {
            Ok(e) => {
                tm.hops.record_span(self.hop, t_start, t_end);
                log_encoded(
                    &e,
                    &sha,
                    shown,
                    request.text_truncated != 0,
                    t_end - t_start,
                );
                header.status = PROMPT_ENCODED;
                header.tokens = e.tokens as u32;
                header.total_tokens = e.total_tokens as u32;
                let d = self.encoder.model().dim;
                let rows = e.context[..e.tokens * d]
                    .iter()
                    .map(|&v| kv_format::dtype::from_bf16(kv_format::dtype::to_bf16(v)))
                    .collect();
                Answer { header, rows }
            }
            Err(why) => {
                tracing::warn!(sha256 = sha, prompt = shown, "refused: {why}");
                header.status = PROMPT_REFUSED;
                header.set_message(&why);
                Answer {
                    header,
                    rows: Vec::new(),
                }
            }
        }
    }

    /// Publishes one answer and wakes the hub.
    fn publish(&self, answer: &Answer) {
        // A refusal has no rows; its sample holds one unread value (no sample is empty).
        let sample = match self.answer_pub.loan_slice(answer.rows.len().max(1)) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("cannot loan an embedding sample: {e:?}");
                return;
            }
        };
        let mut sample = sample;
        sample.payload_mut()[..answer.rows.len()].copy_from_slice(&answer.rows);
        *sample.user_header_mut() = answer.header;
        if let Err(e) = sample.send() {
            tracing::warn!("cannot publish a prompt's embedding: {e:?}");
            return;
        }
        if let Err(e) = self.answer_notifier.notify() {
            tracing::warn!("cannot wake the hub: {e:?}");
        }
    }
}

fn log_encoded(e: &PromptEmbedding, sha: &str, prompt: &str, carried_cut: bool, ns: u64) {
    let ms = ns as f64 / 1e6;
    if e.total_tokens > e.tokens || carried_cut {
        tracing::warn!(
            sha256 = sha,
            prompt,
            tokens = e.tokens,
            total_tokens = e.total_tokens,
            "encoded in {ms:.1} ms, cut to text_len = {} tokens as Wan cuts it (the first {}, then </s>){}",
            e.mask.len(),
            e.tokens.saturating_sub(1),
            if carried_cut {
                "; the frame carried only the prompt's first bytes"
            } else {
                ""
            }
        );
    } else {
        tracing::info!(
            sha256 = sha,
            prompt,
            tokens = e.tokens,
            "encoded in {ms:.1} ms"
        );
    }
}
