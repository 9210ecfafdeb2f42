//! A docked head's ports and its loop, phase by phase: a sample in (silence, handover, counters,
//! the first sample's dock check), its view, the forward into the loaned output, the output's
//! header, then the publish (or, for a standby process, the keep), and between wake-ups the
//! takeover and the idle wait. Nothing here allocates per frame: the output is loaned, a standby
//! process's kept outputs are sized at start.

use super::swap::{Kept, Swap};
use super::{port_error, DockCheck, InputCount, ServeError};
use crate::head::{DockedHead, HeadOutcome};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::Node;
use shm_types::abi::FRAME_REJECTED;
use shm_types::qos::{self, ChannelQos, Ipc};
use shm_types::{HeadOutputHeader, KvCacheView, KvHeader, OutputStatus, ServiceNames, ABI_VERSION};
use std::collections::VecDeque;
use std::path::Path;
use std::time::{Duration, Instant};
use wam_runtime::config::{head_process_name, DockAt, PipelineConfig};
use wam_runtime::{monotonic_ns, HopId, Step, Telemetry};

/// After this long without KV a docked head logs, once, that it is waiting.
const HUB_SILENCE: Duration = Duration::from_secs(2);
/// Outputs a process started by `wamctl head swap` keeps while it waits to take over: the frames
/// it has computed that the serving process may not have answered yet.
const STANDBY_OUTPUTS: usize = 16;

/// The channels of one head process: its input (the hub's cache, or its docked view), its
/// output and the swap service.
pub(super) struct HeadPorts {
    kv_sub: Subscriber<Ipc, [f32], KvHeader>,
    pub(super) kv_listener: Listener<Ipc>,
    out_pub: Publisher<Ipc, [f32], HeadOutputHeader>,
    out_notifier: Notifier<Ipc>,
    swap: Swap,
    out_len: usize,
    /// The input is the head's docked view (`dock_at = "hub"`).
    at_hub: bool,
    namespace: String,
}

impl HeadPorts {
    pub(super) fn open(
        name: &str,
        head: &dyn DockedHead,
        cfg: &PipelineConfig,
        names: &ServiceNames,
        node: &Node<Ipc>,
        stop: &wam_runtime::StopFlag,
    ) -> Result<Self, ServeError> {
        let delivery = cfg.pipeline.delivery;
        // Its input: the hub's whole cache, or its docked view from its dock process.
        let at_hub = cfg.head(name).is_some_and(|h| h.dock_at == DockAt::Hub);
        let (input, kv_qos) = if at_hub {
            (names.head_docked(name), ChannelQos::docked(delivery))
        } else {
            (names.kv(), ChannelQos::new(delivery, cfg.heads.len()))
        };
        let kv = qos::open_channel::<f32, KvHeader>(node, &input, &kv_qos)?;
        let out_name = names.head_out(name);
        let out_qos = ChannelQos::head_output(delivery);
        let out_channel = qos::open_channel::<f32, HeadOutputHeader>(node, &out_name, &out_qos)?;
        let out_len = head.output_len();
        Ok(Self {
            kv_sub: qos::subscriber(&kv, &input, &kv_qos)?,
            kv_listener: qos::listener(node, &input)?,
            out_pub: qos::publisher(&out_channel, &out_name, out_len, &out_qos, stop.shared())?,
            out_notifier: qos::notifier(node, &out_name)?,
            swap: Swap::open(node, &names.head_swap(name))?,
            out_len,
            at_hub,
            namespace: names.namespace().to_string(),
        })
    }

    fn notify_readers(&self) {
        if let Err(e) = self.out_notifier.notify() {
            tracing::warn!("cannot wake the output readers: {e:?}");
        }
    }
}

/// Where a head process stands in a swap (`wamctl head swap`).
struct SwapState {
    /// Computing beside the serving process until it hands over (`--takeover`).
    standby: bool,
    ready_sent: bool,
    kept: VecDeque<Kept>,
    spare: Vec<Kept>,
    /// The serving side: the frame before which it hands over, and to whom.
    handover: Option<(u64, u32)>,
}

/// The quiet wait for a silent hub (crashed, restarting, or no frames): one line, no retries.
struct Silence {
    last_kv: Instant,
    logged: bool,
}

/// A docked head's state between wake-ups.
pub(super) struct HeadLoop<'h> {
    name: String,
    head: &'h mut dyn DockedHead,
    tm: Telemetry,
    input: InputCount,
    hop_compute: HopId,
    out_seq: u64,
    docked: bool,
    target: DockCheck,
    warmup: u64,
    refuse_synthetic: bool,
    test_delay: Option<Duration>,
    silence: Silence,
    /// KV samples refused after docking (logged: the first three, then every hundredth).
    bad_samples: u64,
    swap: SwapState,
    out_shape: [u32; 4],
    ndim: u32,
}

impl<'h> HeadLoop<'h> {
    pub(super) fn new(
        name: &str,
        head: &'h mut dyn DockedHead,
        cfg: &PipelineConfig,
        run_dir: &Path,
        standby: bool,
        ports: &HeadPorts,
    ) -> Result<Self, ServeError> {
        let mut tm = Telemetry::new(Some(run_dir), &head_process_name(name))?;
        let entry = cfg.head(name);
        // A head on another host than the hub reads stamps of another clock: its KV hop is
        // measured by the producer as part of `link.transport[NAME]` instead.
        let remote = entry.is_some_and(|h| cfg.head_is_remote(h));
        let input_hop = format!(
            "{}.transport[{name}]",
            if ports.at_hub { "docked" } else { "kv" }
        );
        let mut input = InputCount::new((!remote).then(|| tm.hops.hop(&input_hop)), input_hop);
        // With an external hub, the first head (on the hub's host, reading the hub itself)
        // records the hub's hops from the stamps in the KV header.
        let first = cfg.heads.first().is_some_and(|h| h.name == name);
        if cfg.hub.external && first && !remote && !ports.at_hub && !standby {
            input.record_external_hub(&mut tm.hops);
        }
        let hop_compute = tm.hops.hop(&format!("head.compute[{name}]"));
        let expected = *head.expected_kv();
        let test_delay = entry
            .map(|h| h.test_delay_ms)
            .filter(|&ms| ms > 0.0)
            .map(|ms| Duration::from_secs_f64(ms / 1e3));
        if let Some(d) = test_delay {
            tracing::warn!(
                head = name,
                "test_delay_ms: every forward is made {d:?} slower on purpose"
            );
        }
        tracing::info!(
            head = name,
            kind = head.kind(),
            namespace = ports.namespace,
            "waiting for the hub's KV: expecting {expected}"
        );
        let spare = if standby {
            tracing::info!(
                head = name,
                "started by `wamctl head swap`: computing beside the serving process until it hands over"
            );
            (0..STANDBY_OUTPUTS)
                .map(|_| Kept {
                    header: HeadOutputHeader::default(),
                    values: vec![0.0; ports.out_len],
                })
                .collect()
        } else {
            Vec::new()
        };
        let dims = head.output_shape();
        let mut out_shape = [0u32; 4];
        out_shape[..dims.len()].copy_from_slice(dims);
        Ok(Self {
            name: name.to_string(),
            refuse_synthetic: head.needs_model_kv() && !entry.is_some_and(|h| h.accept_synthetic),
            ndim: dims.len() as u32,
            out_shape,
            head,
            tm,
            input,
            hop_compute,
            out_seq: 0,
            docked: false,
            target: DockCheck::new(expected),
            warmup: cfg.pipeline.warmup_frames,
            test_delay,
            silence: Silence {
                last_kv: Instant::now(),
                logged: false,
            },
            bad_samples: 0,
            swap: SwapState {
                standby,
                ready_sent: false,
                kept: VecDeque::new(),
                spare,
                handover: None,
            },
        })
    }

    /// One wake-up: every sample waiting, then the takeover, the silence and the wait.
    pub(super) fn step(&mut self, ports: &HeadPorts) -> Result<Step, ServeError> {
        while let Some(sample) = ports
            .kv_sub
            .receive()
            .map_err(port_error("receiving KV failed"))?
        {
            let t_receive = monotonic_ns();
            self.heard_from_hub();
            let h: &KvHeader = sample.user_header();
            if self.hand_over_before(h, ports)? {
                return Ok(Step::Stop);
            }
            // Standby frames are the serving process's to count.
            let measured = h.seq >= self.warmup && !self.swap.standby;
            self.input.observe(&mut self.tm, h, t_receive, measured);
            self.dock_on_first(h, sample.payload().len())?;
            let view = self.view(h, sample.payload());
            let out = ports
                .out_pub
                .loan_slice_uninit(ports.out_len)
                .map_err(port_error("cannot loan an output sample"))?;
            let mut out = out.write_from_fn(|_| 0.0);
            let Some(outcome) = self.compute(h, &view, out.payload_mut(), measured) else {
                continue;
            };
            stamp_output(
                out.user_header_mut(),
                h,
                outcome,
                (self.out_seq, t_receive),
                (self.out_shape, self.ndim, ports.out_len),
            );
            drop(sample);
            let t_publish = monotonic_ns();
            out.user_header_mut().t_head_publish_ns = t_publish;
            if self.swap.standby {
                self.keep(out.user_header(), out.payload(), ports)?;
                continue;
            }
            match out.send() {
                Ok(_) => {
                    self.out_seq += 1;
                    if measured {
                        self.tm.stats.published += 1;
                        self.tm
                            .hops
                            .record_span(self.hop_compute, t_receive, t_publish);
                    }
                    ports.notify_readers();
                }
                Err(e) => tracing::warn!(head = self.name, "publishing the output failed: {e:?}"),
            }
        }
        if self.take_over(ports)? {
            // The loop is still draining samples: look again at once.
            return Ok(Step::Wait(Duration::ZERO));
        }
        if self.docked && !self.silence.logged && self.silence.last_kv.elapsed() >= HUB_SILENCE {
            tracing::info!(
                head = self.name,
                "no KV from the hub for {} s; waiting (a restarted hub is picked up as it publishes)",
                HUB_SILENCE.as_secs()
            );
            self.silence.logged = true;
        }
        self.tm.tick();
        Ok(Step::Wait(idle_wait(
            self.docked,
            self.silence.logged,
            self.swap.standby,
        )))
    }

    /// A sample came: a silence logged before ends.
    fn heard_from_hub(&mut self) {
        if self.silence.logged {
            tracing::info!(
                head = self.name,
                "KV flowing again after {:.1} s",
                self.silence.last_kv.elapsed().as_secs_f64()
            );
            self.silence.logged = false;
        }
        self.silence.last_kv = Instant::now();
    }

    /// The serving side of a swap: a new process's ready fixes the frame before which this one
    /// hands over; at that frame it sends the takeover and stops (`true`).
    fn hand_over_before(&mut self, h: &KvHeader, ports: &HeadPorts) -> Result<bool, ServeError> {
        if self.swap.standby {
            return Ok(false);
        }
        if self.swap.handover.is_none() {
            if let Some(m) = ports.swap.take(shm_types::SWAP_READY)? {
                let at = h.seq.max(m.seq);
                tracing::info!(
                    head = self.name,
                    "a new process (pid {}) computes from frame {}: handing over before frame {at}",
                    m.from_pid,
                    m.seq
                );
                self.swap.handover = Some((at, m.from_pid));
            }
        }
        match self.swap.handover {
            Some((at, to)) if h.seq >= at => {
                ports
                    .swap
                    .send(shm_types::SWAP_TAKEOVER, to, at, self.out_seq)?;
                tracing::info!(
                    head = self.name,
                    "handed over to pid {to} before frame {at} (output {}); stopping",
                    self.out_seq
                );
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// The first sample docks the head: a hub of another shape is refused, naming both.
    fn dock_on_first(&mut self, h: &KvHeader, words: usize) -> Result<(), ServeError> {
        if self.docked {
            return Ok(());
        }
        let dtype = self.target.dock(&self.name, h, words, &*self.head)?;
        tracing::info!(
            head = self.name,
            "docked on the hub's KV ({} MB per frame, {dtype})",
            self.target.layout.total_bytes(dtype) as f64 / 1e6
        );
        self.docked = true;
        Ok(())
    }

    /// The sample's view. After docking, a sample that does not fit (its shape changed, its
    /// length disagrees with its header, or it is the synthetic source's for a head that needs a
    /// model's) is refused, logged the first three times and then every hundredth.
    fn view<'a>(&mut self, h: &'a KvHeader, words: &'a [f32]) -> Result<KvCacheView<'a>, String> {
        let view = if h.kv_source == 0 && self.refuse_synthetic {
            Err(format!(
                "a cache of the hub's synthetic source (an integrity pattern, not a model's K and V); \
                 a {} head computes from the model's: set `source = \"model\"` in [hub], or \
                 `accept_synthetic = true` in [heads.{}] for a transport drill",
                self.head.kind(),
                self.name
            ))
        } else {
            self.target.view(h, words, &*self.head)
        };
        if let Err(why) = &view {
            self.bad_samples += 1;
            if logs_refusal(self.bad_samples) {
                tracing::warn!(
                    head = self.name,
                    seq = h.seq,
                    "KV sample refused ({} so far): {why}",
                    self.bad_samples
                );
            }
        }
        view
    }

    /// The head's forward into `payload`, or an `input_rejected` outcome for a refused view or a
    /// frame the hub flagged (the payload stays all zero: never a value computed from it).
    /// `None`: the head failed on this frame, which gets no output.
    fn compute(
        &mut self,
        h: &KvHeader,
        view: &Result<KvCacheView<'_>, String>,
        payload: &mut [f32],
        measured: bool,
    ) -> Option<HeadOutcome> {
        let rejected = h.frame_flags & FRAME_REJECTED != 0;
        let outcome = match (view, rejected) {
            (Ok(view), false) => {
                let head = &mut *self.head;
                // On the pool: the head's parallel splits are then forks on a worker.
                kernels::on_pool(|| head.forward(view, payload))
            }
            _ => {
                if view.is_err() {
                    self.tm.stats.rejected += u64::from(measured);
                }
                Ok(HeadOutcome {
                    status: OutputStatus::InputRejected,
                    kv_bytes_read: 0,
                })
            }
        };
        if let Some(d) = self.test_delay {
            std::thread::sleep(d);
        }
        match outcome {
            Ok(o) => Some(o),
            Err(e) => {
                self.tm.stats.rejected += u64::from(measured);
                tracing::warn!(
                    head = self.name,
                    seq = h.seq,
                    "no output for this frame: {e}"
                );
                None
            }
        }
    }

    /// A standby process keeps its output (in a buffer sized at start) and says, once, that it is
    /// ready to take over.
    fn keep(
        &mut self,
        header: &HeadOutputHeader,
        values: &[f32],
        ports: &HeadPorts,
    ) -> Result<(), ServeError> {
        let sw = &mut self.swap;
        let mut k = sw
            .spare
            .pop()
            .or_else(|| sw.kept.pop_front())
            .unwrap_or(Kept {
                header: HeadOutputHeader::default(),
                values: vec![0.0; ports.out_len],
            });
        k.header = *header;
        k.values.copy_from_slice(values);
        let seq = k.header.seq;
        sw.kept.push_back(k);
        if !sw.ready_sent {
            ports.swap.send(shm_types::SWAP_READY, 0, seq, 0)?;
            sw.ready_sent = true;
            tracing::info!(head = self.name, "ready to take over from frame {seq}");
        }
        Ok(())
    }

    /// A standby process told to take over publishes its kept outputs from the takeover frame on
    /// and serves from now on (`true`).
    fn take_over(&mut self, ports: &HeadPorts) -> Result<bool, ServeError> {
        if !(self.swap.standby && self.swap.ready_sent) {
            return Ok(false);
        }
        let Some(m) = ports.swap.take(shm_types::SWAP_TAKEOVER)? else {
            return Ok(false);
        };
        self.out_seq = m.out_seq;
        let mut published_kept = 0;
        while let Some(k) = self.swap.kept.pop_front() {
            if k.header.seq >= m.seq {
                let out = ports
                    .out_pub
                    .loan_slice_uninit(ports.out_len)
                    .map_err(port_error("cannot loan an output sample"))?;
                let mut out = out.write_from_slice(&k.values);
                *out.user_header_mut() = k.header;
                out.user_header_mut().out_seq = self.out_seq;
                out.user_header_mut().t_head_publish_ns = monotonic_ns();
                out.send()
                    .map_err(port_error("publishing a kept output failed"))?;
                self.out_seq += 1;
                published_kept += 1;
                if k.header.seq >= self.warmup {
                    self.tm.stats.received += 1;
                    self.tm.stats.published += 1;
                }
            }
            self.swap.spare.push(k);
        }
        ports.notify_readers();
        tracing::info!(
            head = self.name,
            "took over from frame {} (pid {} stopped; {published_kept} kept outputs published)",
            m.seq,
            m.from_pid
        );
        self.swap.standby = false;
        Ok(true)
    }

    /// Writes the run's last counters and logs the stop; returns `result`.
    pub(super) fn finish(mut self, result: Result<(), ServeError>) -> Result<(), ServeError> {
        let error = result
            .as_ref()
            .err()
            .map(|e| wam_runtime::process::error_line(e));
        self.tm.finish(error);
        tracing::info!(
            head = self.name,
            received = self.tm.stats.received,
            published = self.tm.stats.published,
            "head stopped"
        );
        result
    }
}

/// Every header field of the output of frame `h`: its stamps carried over, the head's receive
/// stamp, the outcome, the output's sequence number and shape (the publish stamp comes last).
fn stamp_output(
    oh: &mut HeadOutputHeader,
    h: &KvHeader,
    outcome: HeadOutcome,
    (out_seq, t_receive): (u64, u64),
    (shape, ndim, len): ([u32; 4], u32, usize),
) {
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
    oh.kv_flags = h.frame_flags;
    oh.prompt_seq = h.prompt_seq;
    oh.shape = shape;
    oh.ndim = ndim;
    oh.payload_len = len as u64;
}

/// Whether the `n`-th refused sample is logged: the first three, then every hundredth.
fn logs_refusal(n: u64) -> bool {
    n <= 3 || n.is_multiple_of(100)
}

/// How long the loop sleeps between wake-ups when no event comes. While waiting for a hub
/// (before docking, after a silence) or computing in standby it looks every millisecond: the
/// subscriber attaches its side of a new publisher's connection only when it looks, and a
/// lossless publisher that finds the queue full before that drops the sample as undeliverable.
fn idle_wait(docked: bool, silent: bool, standby: bool) -> Duration {
    let ms = if !docked || silent || standby { 1 } else { 200 };
    Duration::from_millis(ms)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every stamp of the frame reaches the output, and the head's own fields are its.
    #[test]
    fn the_output_header_carries_the_frame_stamps_and_the_outcome() {
        let h = KvHeader {
            seq: 7,
            frame_id: 8,
            t_intended_ns: 1,
            t_frame_publish_ns: 2,
            t_hub_receive_ns: 3,
            t_hub_start_ns: 4,
            t_kv_publish_ns: 5,
            fingerprint: 0xabc,
            ..KvHeader::default()
        };
        let mut oh = HeadOutputHeader::default();
        let outcome = HeadOutcome {
            status: OutputStatus::InputRejected,
            kv_bytes_read: 99,
        };
        stamp_output(&mut oh, &h, outcome, (11, 6), ([2, 3, 0, 0], 2, 6));
        assert_eq!((oh.seq, oh.frame_id, oh.out_seq), (7, 8, 11));
        assert_eq!(
            [
                oh.t_intended_ns,
                oh.t_frame_publish_ns,
                oh.t_hub_receive_ns,
                oh.t_hub_start_ns,
                oh.t_kv_publish_ns,
                oh.t_head_receive_ns
            ],
            [1, 2, 3, 4, 5, 6]
        );
        assert_eq!(oh.status, OutputStatus::InputRejected as u32);
        assert_eq!((oh.hub_fingerprint, oh.kv_bytes_read), (0xabc, 99));
        assert_eq!((oh.shape, oh.ndim, oh.payload_len), ([2, 3, 0, 0], 2, 6));
        assert_eq!(oh.abi_version, ABI_VERSION);
    }

    #[test]
    fn refusals_are_logged_three_times_then_every_hundredth() {
        let logged: Vec<u64> = (1..=300).filter(|&n| logs_refusal(n)).collect();
        assert_eq!(logged, [1, 2, 3, 100, 200, 300]);
    }

    #[test]
    fn the_loop_looks_often_only_while_it_waits_for_a_hub_or_stands_by() {
        assert_eq!(idle_wait(true, false, false), Duration::from_millis(200));
        for (docked, silent, standby) in [
            (false, false, false),
            (true, true, false),
            (true, false, true),
        ] {
            assert_eq!(
                idle_wait(docked, silent, standby),
                Duration::from_millis(1),
                "{docked} {silent} {standby}"
            );
        }
    }
}
