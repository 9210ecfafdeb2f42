//! `hub-worker serve`: the hub process of a pipeline (started by `wamctl run`, or by hand),
//! from start to report: load the KV source, open the frames and the KV channel, start the
//! receive thread ([`crate::receive`]), then for every frame taken check it, fill a loaned KV
//! sample from it, stamp and publish it (a refused frame flagged), and count and time it.

use crate::engine::{load_model, Filled, KvEngine, LoadError};
use crate::frame::FrameSpec;
use crate::handoff::FrameWait;
use crate::prompt_cache::{Online, UsedPrompt};
use crate::receive::{receive_frames, Frame, FrameSubscriber, Handoff, HubFrames, Receiving};
use crate::text::TextEncoderLink;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::LoanError;
use shm_types::abi::{FRAME_PROMPT_PENDING, FRAME_REJECTED};
use shm_types::qos::{self, ChannelError, ChannelQos, Ipc};
use shm_types::{FrameHeader, KvDtype, KvHeader, KvLayout, KvShape};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use wam_runtime::config::KvSource;
use wam_runtime::worker::StartError;
use wam_runtime::{
    monotonic_ns, process, HopHistograms, HopId, PipelineConfig, SeqTracker, ServeArgs, StopFlag,
    Telemetry, Wakeup, Worker,
};

/// The hub failed to start or to serve.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Loading the pipeline, the signal handlers, pinning or the node failed.
    #[error(transparent)]
    Start(#[from] StartError),
    /// The pipeline gives no valid KV shape.
    #[error(transparent)]
    Config(#[from] wam_runtime::ConfigError),
    /// The model source (weights, prompts, stats, VAE) could not be loaded.
    #[error("cannot load the hub model of {}", .config.display())]
    Load {
        config: PathBuf,
        #[source]
        source: Box<LoadError>,
    },
    /// The cache is larger than one sample may hold.
    #[error("a KV payload of {values} values ({words} storage words) exceeds the 2^32 words a sample may hold; shrink the model or the frame")]
    KvTooLarge { values: usize, words: usize },
    /// `[hub.vae]` with the synthetic KV source, which reads no frame.
    #[error("[hub.vae] needs `source = \"model\"`: the synthetic KV source does not read frames")]
    VaeNeedsModel,
    /// A channel or event service could not be opened.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// The latency logs or the ready marker could not be written to the run directory.
    #[error(transparent)]
    RunDir(#[from] std::io::Error),
    /// The receive thread could not be started.
    #[error(transparent)]
    Spawn(std::io::Error),
    /// No KV sample could be loaned from the publisher's pool.
    #[error("cannot loan a KV sample")]
    Loan(#[source] LoanError),
    /// The receive thread failed.
    #[error(transparent)]
    Receive(anyhow::Error),
    /// The receive thread panicked.
    #[error("the hub's receive thread panicked")]
    ReceivePanicked,
}

/// Serves frames from `<ns>/frames` and publishes their KV on `<ns>/kv` until SIGINT/SIGTERM,
/// then writes the counters.
pub fn serve(args: &ServeArgs) -> Result<(), ServeError> {
    let worker = args.start("hub", |cfg| cfg.hub.cores.clone())?;
    let cfg = &worker.cfg;
    let shape = cfg.hub_kv_shape()?;
    let threads = compute_threads(cfg, args.cores.as_deref());
    // Every thread the model spawns (rayon's pool) inherits this process's core mask.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build_global();
    let mut engine = load_engine(cfg, &args.config, threads)?;
    let kv = KvOut::new(shape, cfg.pipeline.kv_dtype)?;
    let spec = FrameSpec {
        latent: cfg.latent_shape(),
        proprio_dim: cfg.hub.model.proprio_dim,
        image: cfg.image_size(),
    };
    if cfg.hub.vae.is_some() && cfg.hub.source != KvSource::Model {
        return Err(ServeError::VaeNeedsModel);
    }
    let (node, names, delivery) = (&worker.node, &worker.names, cfg.pipeline.delivery);

    let frames_qos = ChannelQos::frames(delivery);
    let frames = qos::open_channel::<u8, FrameHeader>(node, &names.frames(), &frames_qos)?;
    let frame_sub = qos::subscriber(&frames, &names.frames(), &frames_qos)?;
    let frame_listener = qos::listener(node, &names.frames())?;

    let kv_qos = ChannelQos::new(delivery, cfg.heads.len());
    let kv_channel = qos::open_channel::<f32, KvHeader>(node, &names.kv(), &kv_qos)?;
    let kv_pub = qos::publisher(
        &kv_channel,
        &names.kv(),
        kv.words,
        &kv_qos,
        worker.stop.shared(),
    )?;
    let kv_notifier = qos::notifier(node, &names.kv())?;

    let online = attach_text_encoder(&mut engine, &worker)?;
    let mut tm = Telemetry::new(Some(&worker.run_dir), "hub")?;
    let same_clock = cfg.producer_host() == cfg.hub_host();
    let mut hops = HubHops::new(&mut tm.hops, same_clock, spec.image.is_some());
    if online {
        hops.text_ready = Some(tm.hops.hop("text.ready"));
        for c in PROMPT_COUNTERS {
            tm.stats.counters.insert(c.into(), 0);
        }
    }
    tracing::info!(
        namespace = names.namespace(),
        delivery = delivery.name(),
        kv_mb = kv.layout.total_bytes(kv.dtype) as f64 / 1e6,
        kv_dtype = kv.dtype.name(),
        pool_samples = kv_qos.pool_samples(),
        threads,
        "hub ready: {} KV source, {}",
        engine.name(),
        kv.shape
    );
    process::mark_ready(&worker.run_dir, "hub")?;
    let mut hub = Hub {
        engine,
        spec,
        kv,
        kv_pub,
        kv_notifier,
        counts: FrameCounts::new(cfg.pipeline.warmup_frames, hops),
        tm,
    };
    let result = hub.run(&worker, frame_sub, frame_listener);
    hub.finish(result)
}

/// The model's compute threads: `[hub] threads`, else one per core pinned to (`--cores`, else
/// `[hub] cores`), else one per core available.
pub fn compute_threads(cfg: &PipelineConfig, cores: Option<&[usize]>) -> usize {
    cfg.hub.threads.unwrap_or_else(|| {
        cores
            .or(cfg.hub.cores.as_deref())
            .map_or_else(|| process::available_cores().len(), <[usize]>::len)
    })
}

/// The counters of a hub with `[text_encoder]` (`ProcessStats::counters`).
const PROMPT_COUNTERS: [&str; 3] = ["prompt.encoded", "prompt.refused", "prompt.previous"];

/// With `[text_encoder]` and the model source: opens the text encoder's channels and asks for
/// the producer's prompt at once (unless the prompts file has it), so that the first frame
/// finds it ready or nearly. Returns whether prompts are encoded online.
fn attach_text_encoder(engine: &mut KvEngine, worker: &Worker) -> Result<bool, ServeError> {
    let (KvEngine::Model(m), Some(te)) = (engine, &worker.cfg.text_encoder) else {
        return Ok(false);
    };
    let link = TextEncoderLink::open(
        &worker.node,
        &worker.names,
        te.model.text_len,
        worker.cfg.hub.model.text_dim,
        worker.stop.shared(),
    )?;
    let first_wait = Duration::from_secs_f64(worker.cfg.pipeline.ready_timeout_s);
    let mut online = Online::new(link, first_wait);
    let cfg = &worker.cfg;
    if !cfg.producer.external {
        let prompt = cfg.producer.prompt();
        if !m
            .prompts
            .book()
            .has(&shm_types::abi::prompt_sha256(&prompt))
        {
            online.request_text(&prompt);
        }
    }
    tracing::info!("prompts: tasks not in the cache are encoded by the text-encoder process ([text_encoder]); frames go on with the previous prompt meanwhile");
    m.prompts.online = Some(online);
    Ok(true)
}

/// The KV source `[hub] source` names; `config`: the pipeline file, for the error.
fn load_engine(
    cfg: &PipelineConfig,
    config: &Path,
    threads: usize,
) -> Result<KvEngine, ServeError> {
    Ok(match cfg.hub.source {
        KvSource::Synthetic => KvEngine::Synthetic,
        KvSource::Model => {
            KvEngine::Model(Box::new(load_model(cfg, threads).map_err(|source| {
                ServeError::Load {
                    config: config.to_path_buf(),
                    source: Box::new(source),
                }
            })?))
        }
    })
}

/// The cache every KV sample holds: its shape, layout, dtype and storage words.
#[derive(Debug, Clone, Copy)]
struct KvOut {
    shape: KvShape,
    layout: KvLayout,
    dtype: KvDtype,
    words: usize,
}

impl KvOut {
    /// Refuses a cache of more storage words than a sample may hold.
    fn new(shape: KvShape, dtype: KvDtype) -> Result<Self, ServeError> {
        let layout = shape.layout();
        let words = dtype.words(layout.total_len());
        if words > u32::MAX as usize {
            return Err(ServeError::KvTooLarge {
                values: layout.total_len(),
                words,
            });
        }
        Ok(Self {
            shape,
            layout,
            dtype,
            words,
        })
    }
}

/// A frame in the compute thread's hands: its header, when the receiving thread took it and
/// when its compute started.
#[derive(Debug, Clone, Copy)]
struct Taken {
    header: FrameHeader,
    t_receive: u64,
    t_start: u64,
}

/// Stamps the KV header `out` of the frame `taken` (all but `t_kv_publish_ns`): the cache's
/// shape and dtype, the frame's ids and stamps, the hub's own, the prompt it was computed with
/// (`FRAME_PROMPT_PENDING` where that is the previous frame's), and `FRAME_REJECTED` where the
/// frame was refused.
fn stamp(
    out: &mut KvHeader,
    kv: &KvOut,
    taken: &Taken,
    (kv_seq, source): (u64, u32),
    prompt: Option<UsedPrompt>,
    refused: bool,
) {
    let h = &taken.header;
    out.write_shape(&kv.shape, kv.dtype);
    out.seq = h.seq;
    out.kv_seq = kv_seq;
    out.frame_id = h.frame_id;
    out.t_intended_ns = h.t_intended_ns;
    out.t_frame_publish_ns = h.t_publish_ns;
    out.t_hub_receive_ns = taken.t_receive;
    out.t_hub_start_ns = taken.t_start;
    out.kv_source = source;
    out.frame_flags = if refused { FRAME_REJECTED } else { 0 };
    out.prompt_sha256 = h.prompt_sha256;
    out.prompt_seq = 0;
    if let (Some(p), false) = (prompt, refused) {
        out.prompt_sha256 = p.sha256;
        out.prompt_seq = p.seq;
        if p.pending {
            out.frame_flags |= FRAME_PROMPT_PENDING;
        }
    }
}

/// The hub's hops.
#[derive(Debug, Clone, Copy)]
struct HubHops {
    /// `frame.transport`, where the producer shares this host's clock (one on another host
    /// stamps with another clock: `link.transport[NAME]` covers it).
    transport: Option<HopId>,
    queue: HopId,
    compute: HopId,
    /// With the VAE, `hub.compute` splits into `hub.vae` (encode) and `hub.dit` (the
    /// transformer).
    vae: Option<(HopId, HopId)>,
    /// With `[text_encoder]`: a prompt asked for → its context ready in the hub.
    text_ready: Option<HopId>,
}

impl HubHops {
    fn new(hops: &mut HopHistograms, same_clock: bool, vae: bool) -> Self {
        Self {
            transport: same_clock.then(|| hops.hop("frame.transport")),
            queue: hops.hop("hub.queue"),
            compute: hops.hop("hub.compute"),
            vae: vae.then(|| (hops.hop("hub.vae"), hops.hop("hub.dit"))),
            text_ready: None,
        }
    }
}

/// What the hub counts of its frames: gaps in their sequence, refusals and the KV published.
/// Warm-up frames leave every counter.
#[derive(Debug)]
struct FrameCounts {
    warmup: u64,
    hops: HubHops,
    frame_seq: SeqTracker,
    /// The next KV sample's `kv_seq`: consecutive per hub start.
    kv_seq: u64,
    /// Refusals logged so far.
    refusals_logged: u64,
}

impl FrameCounts {
    fn new(warmup: u64, hops: HubHops) -> Self {
        Self {
            warmup,
            hops,
            frame_seq: SeqTracker::default(),
            kv_seq: 0,
            refusals_logged: 0,
        }
    }

    /// Counts the frame `taken` (its transport timed) and the frames skipped before it as
    /// `frame.transport` drops; returns whether it is measured. `accepted`: it passed the
    /// frame check, so its wait for the compute thread counts as `hub.queue`.
    fn taken(&mut self, taken: &Taken, accepted: bool, tm: &mut Telemetry) -> bool {
        let h = &taken.header;
        let measured = h.seq >= self.warmup;
        if measured {
            tm.stats.received += 1;
            if let Some(hop) = self.hops.transport {
                tm.hops.record_span(hop, h.t_publish_ns, taken.t_receive);
            }
        }
        // Of the frames skipped before this one, only those at or after the first measured one
        // count.
        let skipped = self
            .frame_seq
            .observe(h.seq)
            .min(h.seq.saturating_sub(self.warmup));
        if skipped > 0 && measured {
            *tm.stats.drops.entry("frame.transport".into()).or_default() += skipped;
        }
        if measured && accepted {
            tm.hops
                .record_span(self.hops.queue, taken.t_receive, taken.t_start);
        }
        measured
    }

    /// Counts a refusal; returns whether to log it: the first few, then every hundredth (a flood
    /// of bad frames must not flood the log).
    fn refused(&mut self, tm: &mut Telemetry) -> bool {
        tm.stats.rejected += 1;
        let log = self.refusals_logged < 5 || tm.stats.rejected.is_multiple_of(100);
        self.refusals_logged += u64::from(log);
        log
    }

    /// Counts the KV of the frame `taken` as sent at `t_publish`: a measured, accepted frame's
    /// as published, timed as `hub.compute` (split at `vae_done`, the VAE's end, with the VAE).
    fn published(
        &mut self,
        taken: &Taken,
        measured_and_accepted: bool,
        t_publish: u64,
        vae_done: Option<u64>,
        tm: &mut Telemetry,
    ) {
        self.kv_seq += 1;
        if measured_and_accepted {
            let t_start = taken.t_start;
            tm.stats.published += 1;
            tm.hops.record_span(self.hops.compute, t_start, t_publish);
            if let (Some((vae, dit)), Some(t)) = (self.hops.vae, vae_done) {
                tm.hops.record_span(vae, t_start, t);
                tm.hops.record_span(dit, t, t_publish);
            }
        }
    }
}

/// The compute thread's state.
struct Hub {
    engine: KvEngine,
    spec: FrameSpec,
    kv: KvOut,
    kv_pub: Publisher<Ipc, [f32], KvHeader>,
    kv_notifier: Notifier<Ipc>,
    counts: FrameCounts,
    tm: Telemetry,
}

impl Hub {
    /// Starts the receive thread, computes every frame taken until the stop (or the receive
    /// thread's end), then stops the receive thread; its error, if any, follows the compute
    /// thread's.
    fn run(
        &mut self,
        worker: &Worker,
        frame_sub: FrameSubscriber,
        frame_listener: Listener<Ipc>,
    ) -> Result<(), ServeError> {
        let (cfg, node, names, stop) = (&worker.cfg, &worker.node, &worker.names, &worker.stop);
        // Frames are received on a thread of their own while this (compute) thread is busy, and
        // taken by this thread itself while it is idle (hub_worker::receive).
        let (frame_tx, frame_rx) = crossbeam_channel::bounded::<Handoff>(1);
        let frame_sub = Arc::new(frame_sub);
        let shared = Arc::new(Receiving::default());
        let frame_event = qos::listener(node, &names.frames())?;
        let stand_aside = cfg.pipeline.wakeup == Wakeup::Waitset;
        let pull = if stand_aside {
            let pulled = qos::listener(node, &names.hub_receive())?;
            Some((qos::notifier(node, &names.hub_receive())?, pulled))
        } else {
            None
        };
        let (pull_notifier, pulled) = pull.unzip();
        let receiver = {
            let (stop, wakeup, back) = (stop.clone(), cfg.pipeline.wakeup, frame_rx.clone());
            let (sub, shared, delivery) =
                (frame_sub.clone(), shared.clone(), cfg.pipeline.delivery);
            std::thread::Builder::new()
                .name("hub-receive".into())
                .spawn(move || {
                    receive_frames(
                        &sub,
                        &frame_listener,
                        pulled.as_ref(),
                        &shared,
                        wakeup,
                        &stop,
                        delivery,
                        &frame_tx,
                        &back,
                    )
                })
                .map_err(ServeError::Spawn)?
        };
        let receive_thread = receiver.thread().clone();
        let mut frames = HubFrames::new(
            &frame_rx,
            &frame_sub,
            &shared,
            &frame_event,
            pull_notifier.as_ref().map(|n| (n, &receive_thread)),
        );
        // The producer's configured rate: the first frames' windows, before their own period is learnt.
        let expected_period = Duration::from_secs_f64(1.0 / cfg.pipeline.rate_hz);
        // The frames' clock goes by their publish stamps where the producer shares this host's clock:
        // a receive stamp is late by the receive thread's wake-up whenever a frame missed the window,
        // and the next window would be late by as much.
        let same_clock = self.counts.hops.transport.is_some();
        let mut frame_wait = FrameWait::new(
            move |h: &Handoff| {
                if same_clock {
                    h.0.user_header().t_publish_ns
                } else {
                    h.1
                }
            },
            cfg.hub.poll_window_us,
            Some(expected_period),
        );
        let result = self.compute_frames(&mut frames, &mut frame_wait, stop);
        // The receive thread stops with the flag, or once this side hung up.
        stop.set();
        receive_thread.unpark();
        drop(frame_rx);
        let received = match receiver.join() {
            Ok(r) => r.map_err(ServeError::Receive),
            Err(_) => Err(ServeError::ReceivePanicked),
        };
        result.and(received)
    }

    /// Takes and computes frames until the stop, or until the receive thread has ended.
    fn compute_frames<F: Fn(&Handoff) -> u64>(
        &mut self,
        frames: &mut HubFrames<'_>,
        frame_wait: &mut FrameWait<Handoff, F>,
        stop: &StopFlag,
    ) -> Result<(), ServeError> {
        while !stop.is_set() {
            self.tm.tick();
            let (frame, t_receive) = match frame_wait.recv(frames, Duration::from_millis(200)) {
                Ok(handoff) => handoff,
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                // The receive thread ended: its result says why.
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
            };
            // The frame is in the compute thread's hands: what follows, its checks included, is
            // hub.compute.
            let t_start = monotonic_ns();
            frames.resume_receiving(frame_wait.next_wake(t_start));
            self.compute(frame, t_receive, t_start)?;
        }
        Ok(())
    }

    /// Checks one frame, fills a loaned KV sample from it (or flags it refused), and publishes
    /// it.
    fn compute(&mut self, frame: Frame, t_receive: u64, t_start: u64) -> Result<(), ServeError> {
        let taken = Taken {
            header: *frame.user_header(),
            t_receive,
            t_start,
        };
        let h = &taken.header;
        let verdict = self.spec.check_frame(h, frame.payload());
        let measured = self.counts.taken(&taken, verdict.is_ok(), &mut self.tm);
        // The KV is written straight into the loaned shared memory: no intermediate buffer.
        let mut sample = self
            .kv_pub
            .loan_slice_uninit(self.kv.words)
            .map_err(ServeError::Loan)?;
        let mut filled = Filled::default();
        let refusal = match verdict {
            Err(e) => Some(e.to_string()),
            Ok(()) => match self.engine.fill(
                h,
                frame.payload(),
                sample.payload_mut(),
                self.kv.dtype,
                self.kv.layout.total_len(),
            ) {
                Ok(f) => {
                    filled = f;
                    None
                }
                Err(e) => Some(e.to_string()),
            },
        };
        self.count_prompts();
        let vae_done = filled.vae_done;
        drop(frame);
        // SAFETY: either `fill` returned Ok and wrote every element, or the sample is flagged
        // FRAME_REJECTED and no head reads its payload (which lies in shared memory the OS
        // handed out zero-filled and that only ever holds f32 values).
        let mut sample = unsafe { sample.assume_init() };
        if let Some(e) = &refusal {
            if self.counts.refused(&mut self.tm) {
                tracing::warn!(rejected = self.tm.stats.rejected, "refused: {e}");
            }
        }
        // A refused frame is still published, flagged, so that every head answers it with a
        // flagged output instead of silence.
        let out: &mut KvHeader = sample.user_header_mut();
        let (kv_seq, source) = (self.counts.kv_seq, self.engine.source_id());
        stamp(
            out,
            &self.kv,
            &taken,
            (kv_seq, source),
            filled.prompt,
            refusal.is_some(),
        );
        let t_publish = monotonic_ns();
        out.t_kv_publish_ns = t_publish;
        match sample.send() {
            Ok(_) => {
                let counted = measured && refusal.is_none();
                self.counts
                    .published(&taken, counted, t_publish, vae_done, &mut self.tm);
                if let Err(e) = self.kv_notifier.notify() {
                    tracing::warn!("cannot wake the heads: {e:?}");
                }
            }
            Err(e) => tracing::warn!(seq = h.seq, "publishing KV failed: {e:?}"),
        }
        Ok(())
    }

    /// With `[text_encoder]`: the prompt counters, and the prompts made ready since the last
    /// frame as `text.ready`.
    fn count_prompts(&mut self) {
        let KvEngine::Model(m) = &mut self.engine else {
            return;
        };
        let Some(online) = m.prompts.online.as_mut() else {
            return;
        };
        let c = online.counts;
        for (name, value) in PROMPT_COUNTERS
            .iter()
            .zip([c.encoded, c.refused, c.previous])
        {
            if let Some(slot) = self.tm.stats.counters.get_mut(*name) {
                *slot = value;
            }
        }
        if let Some(hop) = self.counts.hops.text_ready {
            for (from, to) in online.ready.drain(..) {
                self.tm.hops.record_span(hop, from, to);
            }
        }
    }

    /// Writes the counters with the run's error, and says what was counted.
    fn finish(mut self, result: Result<(), ServeError>) -> Result<(), ServeError> {
        let error = result.as_ref().err().map(|e| process::error_line(e));
        self.tm.finish(error);
        let stats = &self.tm.stats;
        tracing::info!(
            received = stats.received,
            published = stats.published,
            rejected = stats.rejected,
            "hub stopped"
        );
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn config(hub: &str) -> PipelineConfig {
        let text = format!("[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n{hub}\n[frames]\nlatent_size = [1, 4, 4]\n[heads.c]\nkind = \"checksum\"\n");
        PipelineConfig::parse(&text, Path::new("hub.toml")).unwrap()
    }

    fn taken(seq: u64) -> Taken {
        let t = 1_000 * MS + seq * 100 * MS;
        Taken {
            header: FrameHeader {
                seq,
                frame_id: seq + 7,
                t_intended_ns: t,
                t_publish_ns: t + MS,
                ..FrameHeader::default()
            },
            t_receive: t + 2 * MS,
            t_start: t + 5 * MS,
        }
    }

    fn counts(warmup: u64, vae: bool) -> (FrameCounts, Telemetry) {
        let mut tm = Telemetry::new(None, "hub").unwrap();
        let hops = HubHops::new(&mut tm.hops, true, vae);
        (FrameCounts::new(warmup, hops), tm)
    }

    #[test]
    fn threads_follow_the_config_then_the_cores_pinned_to() {
        assert_eq!(compute_threads(&config("threads = 3"), Some(&[0, 1])), 3);
        let pinned = config("cores = [0]");
        assert_eq!(compute_threads(&pinned, None), 1);
        assert_eq!(compute_threads(&pinned, Some(&[0, 1])), 2);
        let free = compute_threads(&config(""), None);
        assert_eq!(free, process::available_cores().len());
    }

    /// Warm-up frames are neither counted nor timed, and the frames skipped before a measured
    /// one count as drops only from the first measured frame on; a refused frame's wait is no
    /// `hub.queue`.
    #[test]
    fn drops_and_hops_leave_the_warmup_out() {
        let (mut c, mut tm) = counts(5, false);
        let (transport, queue) = (c.hops.transport.unwrap(), c.hops.queue);
        assert!(!c.taken(&taken(0), true, &mut tm));
        // Frames 1..=6 skipped: 5 and 6 were measured.
        assert!(c.taken(&taken(7), true, &mut tm));
        assert_eq!(tm.stats.drops.get("frame.transport"), Some(&2));
        assert!(c.taken(&taken(9), false, &mut tm));
        assert_eq!(tm.stats.drops.get("frame.transport"), Some(&3));
        assert_eq!(tm.stats.received, 2);
        assert_eq!(tm.hops.histogram(transport).len(), 2);
        assert!(tm
            .hops
            .histogram(transport)
            .equivalent(MS, tm.hops.histogram(transport).max()));
        // Only frame 7's: frame 9 was refused.
        assert_eq!(tm.hops.histogram(queue).len(), 1);
        assert!(tm
            .hops
            .histogram(queue)
            .equivalent(3 * MS, tm.hops.histogram(queue).max()));
    }

    #[test]
    fn refusals_are_logged_first_five_then_every_hundredth() {
        let (mut c, mut tm) = counts(0, false);
        let logged: Vec<u64> = (1..=300).filter(|_| c.refused(&mut tm)).collect();
        assert_eq!(logged, [1, 2, 3, 4, 5, 100, 200, 300]);
        assert_eq!(tm.stats.rejected, 300);
    }

    /// Every KV sent takes the next `kv_seq`, refused and warm-up frames' too; only a measured,
    /// accepted frame's counts as published and is timed, split at the VAE's end.
    #[test]
    fn every_kv_sent_takes_a_kv_seq_and_only_accepted_ones_are_timed() {
        let (mut c, mut tm) = counts(0, true);
        let (compute, (vae, dit)) = (c.hops.compute, c.hops.vae.unwrap());
        let t = taken(1);
        c.published(&t, false, t.t_start + 9 * MS, None, &mut tm);
        c.published(
            &t,
            true,
            t.t_start + 9 * MS,
            Some(t.t_start + 4 * MS),
            &mut tm,
        );
        assert_eq!((c.kv_seq, tm.stats.published), (2, 1));
        let hist = |hop| tm.hops.histogram(hop);
        assert_eq!(hist(compute).len(), 1);
        assert!(hist(compute).equivalent(hist(compute).max(), 9 * MS));
        assert!(hist(vae).equivalent(hist(vae).max(), 4 * MS));
        assert!(hist(dit).equivalent(hist(dit).max(), 5 * MS));
    }

    #[test]
    fn the_kv_header_carries_the_frames_stamps_and_its_refusal() {
        let cfg = config("");
        let kv = KvOut::new(cfg.hub_kv_shape().unwrap(), KvDtype::Bf16).unwrap();
        let mut t = taken(3);
        t.header.set_prompt("open the drawer");
        let mut out = KvHeader::default();
        stamp(&mut out, &kv, &t, (11, 1), None, false);
        assert_eq!((out.seq, out.kv_seq, out.frame_id), (3, 11, 10));
        assert_eq!(out.t_intended_ns, t.header.t_intended_ns);
        assert_eq!(out.t_frame_publish_ns, t.header.t_publish_ns);
        assert_eq!(
            (out.t_hub_receive_ns, out.t_hub_start_ns),
            (t.t_receive, t.t_start)
        );
        assert_eq!((out.kv_source, out.frame_flags), (1, 0));
        assert_eq!(out.prompt_sha256, t.header.prompt_sha256);
        assert_eq!(out.dtype, KvDtype::Bf16 as u32);
        assert_eq!(out.payload_len as usize, kv.layout.total_len());
        assert_eq!(out.prompt_seq, 0);
        // Computed with the previous frame's prompt: that one is named, and flagged.
        let previous = UsedPrompt {
            seq: 4,
            sha256: [7; 32],
            pending: true,
        };
        stamp(&mut out, &kv, &t, (12, 1), Some(previous), false);
        assert_eq!((out.prompt_seq, out.prompt_sha256), (4, [7; 32]));
        assert_eq!(out.frame_flags, FRAME_PROMPT_PENDING);
        let own = UsedPrompt {
            pending: false,
            ..previous
        };
        stamp(&mut out, &kv, &t, (12, 1), Some(own), false);
        assert_eq!(out.frame_flags, 0);
        stamp(&mut out, &kv, &t, (12, 0), Some(own), true);
        assert_eq!(out.frame_flags, FRAME_REJECTED);
        assert_eq!(out.prompt_seq, 0);
    }

    /// The limit is in storage words: a cache just over it in f32 fits it in bf16.
    #[test]
    fn a_cache_larger_than_a_sample_is_refused() {
        let shape = config("").hub_kv_shape().unwrap();
        let layers = |num_layers| KvShape {
            num_layers,
            ..shape
        };
        let per_layer = layers(2).layout().total_len() - layers(1).layout().total_len();
        let fixed = layers(1).layout().total_len() - per_layer;
        let over = ((u32::MAX as usize - fixed) / per_layer + 1) as u32;
        let e = KvOut::new(layers(over), KvDtype::F32).unwrap_err();
        assert!(matches!(e, ServeError::KvTooLarge { .. }), "{e}");
        assert!(e.to_string().contains("exceeds the 2^32 words"), "{e}");
        assert!(KvOut::new(layers(over), KvDtype::Bf16).is_ok());
        assert!(KvOut::new(layers(over - 1), KvDtype::F32).is_ok());
    }
}
