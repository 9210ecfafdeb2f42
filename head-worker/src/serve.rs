//! The process around every docked head: dock check, zero-copy KV view, output loaned from shared
//! memory, hop timing, drops, counters. A head only implements [`crate::head::DockedHead`]; any
//! crate can run its own head as a docked process with [`run_head`].

use crate::head::{DockedHead, HeadOutcome};
use shm_types::abi::FRAME_REJECTED;
use shm_types::qos::{self, ChannelError, ChannelQos};
use shm_types::{
    HeadOutputHeader, KvCacheView, KvDtype, KvHeader, KvShape, OutputStatus, ABI_VERSION,
};
use std::time::Duration;
use wam_runtime::config::{head_process_name, DockAt};
use wam_runtime::wait::LoopError;
use wam_runtime::{monotonic_ns, process, serve_loop, HopId, SeqTracker, Step, Telemetry, Worker};

/// After this long without KV a docked head logs, once, that it is waiting.
const HUB_SILENCE: Duration = Duration::from_secs(2);
/// Outputs a process started by `wamctl head swap` keeps while it waits to take over: the frames
/// it has computed that the serving process may not have answered yet.
const STANDBY_OUTPUTS: usize = 16;

/// The swap service of one head: how its serving process and a new one started by `wamctl head
/// swap` agree on the frame between which the new one takes over. The new one computes every
/// frame from its first (`s0`) on, keeping its outputs, and says so (ready); the serving one,
/// before its next frame `x`, fixes the takeover frame `S = max(x, s0)`, answers every frame
/// before it, then tells the new one (takeover: `S` and its next `out_seq`) and stops; the new
/// one publishes its kept outputs from `S` on and serves. In `lossless` delivery both read every
/// frame, so none is missed and none is answered twice.
struct Swap {
    publisher: iceoryx2::port::publisher::Publisher<qos::Ipc, shm_types::SwapMessage, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<qos::Ipc, shm_types::SwapMessage, ()>,
    pid: u32,
}

impl Swap {
    fn open(node: &iceoryx2::prelude::Node<qos::Ipc>, service: &str) -> Result<Self, ServeError> {
        let channel = qos::swap_channel(node, service)?;
        let publisher = channel
            .publisher_builder()
            .create()
            .map_err(port_error(format!("cannot publish on {service}")))?;
        let subscriber = channel
            .subscriber_builder()
            .create()
            .map_err(port_error(format!("cannot subscribe to {service}")))?;
        Ok(Self {
            publisher,
            subscriber,
            pid: std::process::id(),
        })
    }

    fn send(&self, kind: u32, to_pid: u32, seq: u64, out_seq: u64) -> Result<(), ServeError> {
        let msg = shm_types::SwapMessage {
            kind,
            from_pid: self.pid,
            to_pid,
            reserved: 0,
            seq,
            out_seq,
        };
        self.publisher
            .send_copy(msg)
            .map(|_| ())
            .map_err(port_error("cannot send a swap message"))
    }

    /// The newest message of `kind` from another process (for takeovers: addressed to us).
    fn take(&self, kind: u32) -> Result<Option<shm_types::SwapMessage>, ServeError> {
        let mut found = None;
        while let Some(m) = self
            .subscriber
            .receive()
            .map_err(port_error("cannot read the swap service"))?
        {
            let m = *m.payload();
            let to_us = kind != shm_types::SWAP_TAKEOVER || m.to_pid == self.pid;
            if m.kind == kind && m.from_pid != self.pid && to_us {
                found = Some(m);
            }
        }
        Ok(found)
    }
}

/// An output a standby process computed, kept until it takes over.
struct Kept {
    header: HeadOutputHeader,
    values: Vec<f32>,
}

/// Serving a head failed.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A channel could not be opened or set up.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// The run directory could not be written.
    #[error("cannot write to the run directory: {0}")]
    Io(#[from] std::io::Error),
    /// The pipeline file is invalid.
    #[error(transparent)]
    Config(#[from] wam_runtime::ConfigError),
    /// An iceoryx2 port failed; `action` says what the process was doing.
    #[error("{action}: {source}")]
    Port {
        action: std::borrow::Cow<'static, str>,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The head refuses the cache it was to dock on (the reason names both sides).
    #[error("head {head:?} refuses to dock: {reason}")]
    Refused { head: String, reason: String },
    /// `dock_at = "hub"` for a head that has no docking of its own.
    #[error("heads.{head}.dock_at = \"hub\": a {kind} head docks in its own process only")]
    NoDockAtHub { head: String, kind: &'static str },
    /// The WaitSet could not be set up.
    #[error("cannot set up the WaitSet: {0}")]
    WaitSet(String),
}

/// A [`ServeError::Port`] for an iceoryx2 failure while doing `action` (a `&'static str`
/// costs nothing: the per-frame calls allocate only when they fail).
pub(crate) fn port_error<E: std::error::Error + Send + Sync + 'static>(
    action: impl Into<std::borrow::Cow<'static, str>>,
) -> impl FnOnce(E) -> ServeError {
    let action = action.into();
    move |e| ServeError::Port {
        action,
        source: Box::new(e),
    }
}

/// The zero-copy view of one sample (storage `words`) in its header's dtype, or why it does not
/// fit the layout or the head.
fn view_of<'a>(
    h: &'a KvHeader,
    layout: shm_types::KvLayout,
    words: &'a [f32],
    head: &dyn DockedHead,
) -> Result<KvCacheView<'a>, String> {
    let dtype = KvDtype::from_u32(h.dtype)
        .ok_or_else(|| format!("KV dtype code {} is unknown to this head", h.dtype))?;
    if !head.reads(dtype) {
        return Err(refuses_dtype(head, dtype));
    }
    KvCacheView::from_words(h, layout, words).ok_or_else(|| {
        format!(
            "KV sample of {} storage words, the layout needs {} ({} {dtype} values)",
            words.len(),
            dtype.words(layout.total_len()),
            layout.total_len()
        )
    })
}

/// The cache a process docks on: its shape, and the layout and fingerprint derived from it once.
pub(crate) struct DockCheck {
    pub(crate) shape: KvShape,
    pub(crate) layout: shm_types::KvLayout,
    fingerprint: u64,
}

impl DockCheck {
    pub(crate) fn new(shape: KvShape) -> Self {
        Self {
            layout: shape.layout(),
            fingerprint: shape.fingerprint(),
            shape,
        }
    }

    /// The first sample docks: a cache of another shape, or of a dtype `head` cannot read, is
    /// refused (the process exits naming both). Returns the dtype docked on.
    pub(crate) fn dock(
        &self,
        name: &str,
        h: &KvHeader,
        words: usize,
        head: &dyn DockedHead,
    ) -> Result<KvDtype, ServeError> {
        let refuse = |reason: String| ServeError::Refused {
            head: name.to_string(),
            reason,
        };
        h.check_dock(&self.shape, words)
            .map_err(|e| refuse(e.to_string()))?;
        // check_dock accepted the dtype code: it is a known one.
        let dtype = KvDtype::from_u32(h.dtype).unwrap_or_default();
        if !head.reads(dtype) {
            return Err(refuse(refuses_dtype(head, dtype)));
        }
        Ok(dtype)
    }

    /// The view of a sample after docking, checked against the shape again only when its header
    /// says something changed (another fingerprint or ABI version).
    pub(crate) fn view<'a>(
        &self,
        h: &'a KvHeader,
        words: &'a [f32],
        head: &dyn DockedHead,
    ) -> Result<KvCacheView<'a>, String> {
        if h.fingerprint != self.fingerprint || h.abi_version != ABI_VERSION {
            h.check_dock(&self.shape, words.len())
                .map_err(|e| e.to_string())?;
        }
        view_of(h, self.layout, words, head)
    }
}

/// The counters of one process's KV input: the transport hop (where this process shares the
/// publisher's clock) and the gaps in the publisher's sequence, as drops of `drops_key`.
pub(crate) struct InputCount {
    hop: Option<HopId>,
    drops_key: String,
    seq: SeqTracker,
}

impl InputCount {
    pub(crate) fn new(hop: Option<HopId>, drops_key: String) -> Self {
        Self {
            hop,
            drops_key,
            seq: SeqTracker::default(),
        }
    }

    /// Counts one sample received at `t_receive`; warm-up frames (not `measured`) leave every
    /// counter, drops included.
    pub(crate) fn observe(
        &mut self,
        tm: &mut Telemetry,
        h: &KvHeader,
        t_receive: u64,
        measured: bool,
    ) {
        if measured {
            tm.stats.received += 1;
            if let Some(hop) = self.hop {
                tm.hops.record_span(hop, h.t_kv_publish_ns, t_receive);
            }
        }
        let skipped = self.seq.observe(h.kv_seq);
        if skipped > 0 && measured {
            *tm.stats.drops.entry(self.drops_key.clone()).or_default() += skipped;
        }
    }
}

/// Why `head` cannot read a cache of `dtype`: both dtypes named.
fn refuses_dtype(head: &dyn DockedHead, dtype: KvDtype) -> String {
    let other = KvDtype::ALL
        .into_iter()
        .find(|&d| d != dtype && head.reads(d));
    match other {
        Some(o) => format!(
            "a {} head reads a {o} KV cache only, and the hub publishes {dtype}: set `[pipeline] kv_dtype = \"{o}\"`",
            head.kind()
        ),
        None => format!("a {} head reads no KV dtype (the hub publishes {dtype})", head.kind()),
    }
}

/// Docks `head` (configured as `[heads.<name>]` of `worker`'s pipeline) on the hub's KV and
/// publishes its outputs on `<ns>/heads/<name>/out` until the worker's stop flag is set. Returns an
/// error naming both shapes when the hub's KV is not the shape the head expects.
pub fn run_head(name: &str, head: &mut dyn DockedHead, worker: Worker) -> Result<(), ServeError> {
    let Worker {
        takeover: worker_takeover,
        cfg,
        names,
        stop,
        run_dir,
        node,
    } = worker;
    let process_name = head_process_name(name);
    let expected = *head.expected_kv();
    let delivery = cfg.pipeline.delivery;

    // Its input: the hub's whole cache, or its docked view from its dock process beside the hub.
    let at_hub = cfg.head(name).is_some_and(|h| h.dock_at == DockAt::Hub);
    let (input, kv_qos) = if at_hub {
        (names.head_docked(name), ChannelQos::docked(delivery))
    } else {
        (names.kv(), ChannelQos::new(delivery, cfg.heads.len()))
    };
    let kv = qos::open_channel::<f32, KvHeader>(&node, &input, &kv_qos)?;
    let kv_sub = qos::subscriber(&kv, &input, &kv_qos)?;
    let kv_listener = qos::listener(&node, &input)?;

    let out_name = names.head_out(name);
    let out_qos = ChannelQos::head_output(delivery);
    let out_channel = qos::open_channel::<f32, HeadOutputHeader>(&node, &out_name, &out_qos)?;
    let out_len = head.output_len();
    let out_pub = qos::publisher(&out_channel, &out_name, out_len, &out_qos, stop.shared())?;
    let out_notifier = qos::notifier(&node, &out_name)?;
    let swap = Swap::open(&node, &names.head_swap(name))?;
    // `--takeover`: computing beside the serving process until it hands over.
    let mut standby = worker_takeover;
    let mut ready_sent = false;
    let mut kept: std::collections::VecDeque<Kept> = std::collections::VecDeque::new();
    let mut spare: Vec<Kept> = Vec::new();
    // The serving side: the frame before which it hands over, and to whom.
    let mut handover: Option<(u64, u32)> = None;
    let mut out_shape = [0u32; 4];
    let dims = head.output_shape();
    out_shape[..dims.len()].copy_from_slice(dims);
    let ndim = dims.len() as u32;

    let mut tm = Telemetry::new(Some(&run_dir), &process_name)?;
    // A head on another host than the hub reads stamps of another clock: its KV hop is measured
    // by the producer as part of `link.transport[NAME]` instead.
    let remote = cfg.head(name).is_some_and(|h| cfg.head_is_remote(h));
    let input_hop = if at_hub { "docked" } else { "kv" };
    let mut input = InputCount::new(
        (!remote).then(|| tm.hops.hop(&format!("{input_hop}.transport[{name}]"))),
        format!("{input_hop}.transport[{name}]"),
    );
    let hop_compute = tm.hops.hop(&format!("head.compute[{name}]"));
    let mut out_seq: u64 = 0;
    let mut docked = false;
    let target = DockCheck::new(expected);
    let layout = target.layout;
    let warmup = cfg.pipeline.warmup_frames;
    let refuse_synthetic =
        head.needs_model_kv() && !cfg.head(name).is_some_and(|h| h.accept_synthetic);
    let test_delay = cfg
        .head(name)
        .map(|h| h.test_delay_ms)
        .filter(|&ms| ms > 0.0)
        .map(|ms| Duration::from_secs_f64(ms / 1e3));
    if let Some(d) = test_delay {
        tracing::warn!(
            head = name,
            "test_delay_ms: every forward is made {d:?} slower on purpose"
        );
    }
    // A silent hub (crashed, restarting, or no frames) is waited for quietly: one line, no retries.
    let mut last_kv = std::time::Instant::now();
    let mut silent_logged = false;
    // KV samples refused after docking (logged: the first three, then every hundredth).
    let mut bad_samples: u64 = 0;

    tracing::info!(
        head = name,
        kind = head.kind(),
        namespace = names.namespace(),
        "waiting for the hub's KV: expecting {expected}"
    );
    if standby {
        tracing::info!(
            head = name,
            "started by `wamctl head swap`: computing beside the serving process until it hands over"
        );
        spare = (0..STANDBY_OUTPUTS)
            .map(|_| Kept {
                header: HeadOutputHeader::default(),
                values: vec![0.0; out_len],
            })
            .collect();
    }
    process::mark_ready(&run_dir, &process_name)?;

    let result = serve_loop(
        &[&kv_listener],
        cfg.pipeline.wakeup,
        &stop,
        || -> Result<Step, ServeError> {
            while let Some(sample) = kv_sub
                .receive()
                .map_err(port_error("receiving KV failed"))?
            {
                let t_receive = monotonic_ns();
                if silent_logged {
                    tracing::info!(
                        head = name,
                        "KV flowing again after {:.1} s",
                        last_kv.elapsed().as_secs_f64()
                    );
                    silent_logged = false;
                }
                last_kv = std::time::Instant::now();
                let h: &KvHeader = sample.user_header();
                if !standby {
                    if handover.is_none() {
                        if let Some(m) = swap.take(shm_types::SWAP_READY)? {
                            let at = h.seq.max(m.seq);
                            tracing::info!(
                                head = name,
                                "a new process (pid {}) computes from frame {}: handing over before frame {at}",
                                m.from_pid,
                                m.seq
                            );
                            handover = Some((at, m.from_pid));
                        }
                    }
                    if let Some((at, to)) = handover {
                        if h.seq >= at {
                            swap.send(shm_types::SWAP_TAKEOVER, to, at, out_seq)?;
                            tracing::info!(
                                head = name,
                                "handed over to pid {to} before frame {at} (output {out_seq}); stopping"
                            );
                            return Ok(Step::Stop);
                        }
                    }
                }
                // Standby frames are the serving process's to count.
                let measured = h.seq >= warmup && !standby;
                input.observe(&mut tm, h, t_receive, measured);
                // The first sample docks the head: a hub of another shape is refused, naming both.
                if !docked {
                    let dtype = target.dock(name, h, sample.payload().len(), head)?;
                    tracing::info!(
                        head = name,
                        "docked on the hub's KV ({} MB per frame, {dtype})",
                        layout.total_bytes(dtype) as f64 / 1e6
                    );
                    docked = true;
                }
                // Afterwards a sample that does not fit (its shape changed, its length disagrees
                // with its header) is answered with an `input_rejected` output, and the head
                // serves the next one.
                let view = if h.kv_source == 0 && refuse_synthetic {
                    Err(format!(
                        "a cache of the hub's synthetic source (an integrity pattern, not a model's K and V); \
                         a {} head computes from the model's: set `source = \"model\"` in [hub], or \
                         `accept_synthetic = true` in [heads.{name}] for a transport drill",
                        head.kind()
                    ))
                } else {
                    target.view(h, sample.payload(), head)
                };
                if let Err(why) = &view {
                    bad_samples += 1;
                    if bad_samples <= 3 || bad_samples.is_multiple_of(100) {
                        tracing::warn!(
                            head = name,
                            seq = h.seq,
                            "KV sample refused ({bad_samples} so far): {why}"
                        );
                    }
                }
                let out = out_pub
                    .loan_slice_uninit(out_len)
                    .map_err(port_error("cannot loan an output sample"))?;
                let mut out = out.write_from_fn(|_| 0.0);
                // A refused frame gets a flagged, all-zero output: never a value computed from it.
                let rejected = h.frame_flags & FRAME_REJECTED != 0;
                let outcome = match (&view, rejected) {
                    (Ok(view), false) => {
                        let (head, payload) = (&mut *head, out.payload_mut());
                        // On the pool: the head's parallel splits are then forks on a worker.
                        kernels::on_pool(|| head.forward(view, payload))
                    }
                    (Err(_), _) | (_, true) => {
                        if view.is_err() {
                            tm.stats.rejected += u64::from(measured);
                        }
                        Ok(HeadOutcome {
                            status: OutputStatus::InputRejected,
                            kv_bytes_read: 0,
                        })
                    }
                };
                if let Some(d) = test_delay {
                    std::thread::sleep(d);
                }
                let outcome = match outcome {
                    Ok(o) => o,
                    Err(e) => {
                        tm.stats.rejected += u64::from(measured);
                        tracing::warn!(head = name, seq = h.seq, "no output for this frame: {e}");
                        continue;
                    }
                };
                let oh: &mut HeadOutputHeader = out.user_header_mut();
                oh.abi_version = ABI_VERSION;
                oh.status = outcome.status as u32;
                oh.seq = h.seq;
                oh.out_seq = out_seq;
                oh.frame_id = h.frame_id;
                oh.t_intended_ns = h.t_intended_ns;
                oh.t_frame_publish_ns = h.t_frame_publish_ns;
                oh.t_hub_receive_ns = h.t_hub_receive_ns;
                oh.t_hub_start_ns = h.t_hub_start_ns;
                oh.t_kv_publish_ns = h.t_kv_publish_ns;
                oh.t_head_receive_ns = t_receive;
                oh.hub_fingerprint = h.fingerprint;
                oh.kv_bytes_read = outcome.kv_bytes_read;
                oh.shape = out_shape;
                oh.ndim = ndim;
                oh.payload_len = out_len as u64;
                drop(sample);
                let t_publish = monotonic_ns();
                out.user_header_mut().t_head_publish_ns = t_publish;
                if standby {
                    let mut k = spare.pop().or_else(|| kept.pop_front()).unwrap_or(Kept {
                        header: HeadOutputHeader::default(),
                        values: vec![0.0; out_len],
                    });
                    k.header = *out.user_header();
                    k.values.copy_from_slice(out.payload());
                    let seq = k.header.seq;
                    kept.push_back(k);
                    if !ready_sent {
                        swap.send(shm_types::SWAP_READY, 0, seq, 0)?;
                        ready_sent = true;
                        tracing::info!(head = name, "ready to take over from frame {seq}");
                    }
                    continue;
                }
                match out.send() {
                    Ok(_) => {
                        out_seq += 1;
                        if measured {
                            tm.stats.published += 1;
                            tm.hops.record_span(hop_compute, t_receive, t_publish);
                        }
                        if let Err(e) = out_notifier.notify() {
                            tracing::warn!("cannot wake the output readers: {e:?}");
                        }
                    }
                    Err(e) => tracing::warn!(head = name, "publishing the output failed: {e:?}"),
                }
            }
            if standby && ready_sent {
                if let Some(m) = swap.take(shm_types::SWAP_TAKEOVER)? {
                    out_seq = m.out_seq;
                    let mut published_kept = 0;
                    while let Some(k) = kept.pop_front() {
                        if k.header.seq >= m.seq {
                            let out = out_pub
                                .loan_slice_uninit(out_len)
                                .map_err(port_error("cannot loan an output sample"))?;
                            let mut out = out.write_from_slice(&k.values);
                            *out.user_header_mut() = k.header;
                            out.user_header_mut().out_seq = out_seq;
                            out.user_header_mut().t_head_publish_ns = monotonic_ns();
                            out.send()
                                .map_err(port_error("publishing a kept output failed"))?;
                            out_seq += 1;
                            published_kept += 1;
                            if k.header.seq >= warmup {
                                tm.stats.received += 1;
                                tm.stats.published += 1;
                            }
                        }
                        spare.push(k);
                    }
                    if let Err(e) = out_notifier.notify() {
                        tracing::warn!("cannot wake the output readers: {e:?}");
                    }
                    tracing::info!(
                        head = name,
                        "took over from frame {} (pid {} stopped; {published_kept} kept outputs published)",
                        m.seq,
                        m.from_pid
                    );
                    standby = false;
                    // The loop is still draining samples: look again at once.
                    return Ok(Step::Wait(Duration::ZERO));
                }
            }
            if docked && !silent_logged && last_kv.elapsed() >= HUB_SILENCE {
                tracing::info!(
                    head = name,
                    "no KV from the hub for {} s; waiting (a restarted hub is picked up as it publishes)",
                    HUB_SILENCE.as_secs()
                );
                silent_logged = true;
            }
            tm.tick();
            // While waiting for a hub (before docking, or after a silence), look every
            // millisecond: the subscriber attaches its side of a new publisher's connection only
            // when it looks, and a lossless publisher that finds the queue full before that drops
            // the sample as undeliverable.
            let wait = if !docked || silent_logged || standby {
                1
            } else {
                200
            };
            Ok(Step::Wait(Duration::from_millis(wait)))
        },
    );
    let error = result
        .as_ref()
        .err()
        .map(|e| wam_runtime::process::error_line(e));
    tm.finish(error);
    tracing::info!(
        head = name,
        received = tm.stats.received,
        published = tm.stats.published,
        "head stopped"
    );
    result.map_err(|e| match e {
        LoopError::Step(e) => e,
        LoopError::WaitSet(w) => ServeError::WaitSet(w),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::KvShape;

    /// A head that reads f32 caches only.
    struct F32Only(KvShape);

    impl DockedHead for F32Only {
        fn kind(&self) -> &'static str {
            "f32-only"
        }
        fn expected_kv(&self) -> &KvShape {
            &self.0
        }
        fn output_shape(&self) -> &[u32] {
            &[1]
        }
        fn reads(&self, dtype: KvDtype) -> bool {
            dtype == KvDtype::F32
        }
        fn forward(
            &mut self,
            _: &KvCacheView<'_>,
            _: &mut [f32],
        ) -> Result<crate::head::HeadOutcome, crate::head::HeadError> {
            unreachable!("never docked in this test")
        }
    }

    #[test]
    fn a_head_refuses_a_dtype_it_cannot_read_naming_both() {
        let shape = KvShape::wan(1, [1, 1, 2], (1, 6), (1, 4)).unwrap();
        let head = F32Only(shape);
        let layout = shape.layout();
        let words = vec![0.0f32; layout.total_len()];
        let mut h = KvHeader::default();
        h.write_shape(&shape, KvDtype::F32);
        assert!(view_of(&h, layout, &words, &head).is_ok());
        h.write_shape(&shape, KvDtype::Bf16);
        let half = &words[..KvDtype::Bf16.words(layout.total_len())];
        let msg = view_of(&h, layout, half, &head).unwrap_err();
        assert!(
            msg.contains("f32 KV cache only") && msg.contains("publishes bf16"),
            "{msg}"
        );
        // A sample of the wrong size for its dtype is refused with both counts.
        h.write_shape(&shape, KvDtype::F32);
        let msg = view_of(&h, layout, half, &head).unwrap_err();
        let want = format!(
            "{} storage words, the layout needs {}",
            half.len(),
            words.len()
        );
        assert!(msg.contains(&want), "{msg}");
    }
}
