//! The dock process of a head with `dock_at = "hub"` (`head-worker serve --head NAME --dock`,
//! process `dock-NAME`, beside the hub): it reads the hub's whole cache in place, runs the head's
//! docking on it ([`DockedHead::dock`]: layer mix, projections, key norm, re-rotation; docs/design.md
//! §5.2), and publishes the docked view, `L_a` layers of fused `[S_v, D'_a]` K̃ and Ṽ in f32, on
//! `<ns>/heads/NAME/docked`, written straight into the loaned sample. The head reads that instead
//! of the cache and runs the rest ([`DockedHead::forward_docked`]): the same output as docking
//! itself, for the bytes of its docked view only (what crosses a link to another host).
//!
//! Every frame the hub publishes is answered: a sample the dock cannot read (or a frame the hub
//! refused) goes on flagged `FRAME_REJECTED`, so that the head answers it with a flagged output.

use crate::head::DockedHead;
use crate::serve::{port_error, DockCheck, InputCount, ServeError};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::Node;
use shm_types::abi::FRAME_REJECTED;
use shm_types::qos::{self, ChannelQos, Ipc};
use shm_types::{KvDtype, KvHeader, KvShape, ServiceNames, ABI_VERSION};
use wam_runtime::config::{dock_process_name, PipelineConfig};
use wam_runtime::{monotonic_ns, process, serve_loop, HopId, Step, Telemetry, Worker};

/// Runs the docking of head `name` beside the hub until the worker's stop flag is set.
pub fn run_dock(name: &str, head: &mut dyn DockedHead, worker: Worker) -> Result<(), ServeError> {
    let Worker {
        cfg,
        names,
        stop,
        run_dir,
        node,
        ..
    } = worker;
    let process_name = dock_process_name(name);
    let docked = head.docked_shape().ok_or_else(|| ServeError::NoDockAtHub {
        head: name.to_string(),
        kind: head.kind(),
    })?;
    let ports = DockPorts::open(name, &docked, &cfg, &names, &node, &stop)?;
    let mut tm = Telemetry::new(Some(&run_dir), &process_name)?;
    let mut dock = DockLoop {
        name,
        input: InputCount::new(
            Some(tm.hops.hop(&format!("kv.transport[{name}]"))),
            format!("kv.transport[{name}]"),
        ),
        hop_compute: tm.hops.hop(&format!("dock.compute[{name}]")),
        target: DockCheck::new(*head.expected_kv()),
        docked,
        warmup: cfg.pipeline.warmup_frames,
        checked: false,
        bad_samples: 0,
    };
    tracing::info!(
        head = name,
        "docking beside the hub: {} in, {} MB of docked view out per frame on {}",
        head.expected_kv(),
        (ports.out_len * 4) as f64 / 1e6,
        ports.out_name
    );
    process::mark_ready(&run_dir, &process_name)?;
    let result = serve_loop(&[&ports.kv_listener], cfg.pipeline.wakeup, &stop, || {
        while let Some(sample) = ports
            .kv_sub
            .receive()
            .map_err(port_error("receiving KV failed"))?
        {
            dock.step(&ports, &mut tm, head, sample)?;
        }
        tm.tick();
        // Before the first sample, look every millisecond (a lossless publisher finding the
        // queue of a subscriber that has not attached yet drops the sample).
        let wait = if dock.checked { 200 } else { 1 };
        Ok(Step::Wait(std::time::Duration::from_millis(wait)))
    });
    let error = match &result {
        Err(e) => Some(e.to_string()),
        Ok(()) => None,
    };
    tm.finish(error);
    result.map_err(|e| match e {
        wam_runtime::wait::LoopError::WaitSet(s) => ServeError::WaitSet(s),
        wam_runtime::wait::LoopError::Step(e) => e,
    })
}

/// The dock process's channels: the hub's cache in, the docked view out.
struct DockPorts {
    kv_sub: Subscriber<Ipc, [f32], KvHeader>,
    kv_listener: Listener<Ipc>,
    out_pub: Publisher<Ipc, [f32], KvHeader>,
    out_notifier: Notifier<Ipc>,
    out_name: String,
    out_len: usize,
}

impl DockPorts {
    fn open(
        name: &str,
        docked: &KvShape,
        cfg: &PipelineConfig,
        names: &ServiceNames,
        node: &Node<Ipc>,
        stop: &wam_runtime::StopFlag,
    ) -> Result<Self, ServeError> {
        let delivery = cfg.pipeline.delivery;
        let kv_qos = ChannelQos::new(delivery, cfg.heads.len());
        let kv = qos::open_channel::<f32, KvHeader>(node, &names.kv(), &kv_qos)?;
        let out_name = names.head_docked(name);
        let out_qos = ChannelQos::docked(delivery);
        let out_channel = qos::open_channel::<f32, KvHeader>(node, &out_name, &out_qos)?;
        let out_len = docked.layout().total_len();
        Ok(Self {
            kv_sub: qos::subscriber(&kv, &names.kv(), &kv_qos)?,
            kv_listener: qos::listener(node, &names.kv())?,
            out_pub: qos::publisher(&out_channel, &out_name, out_len, &out_qos, stop.shared())?,
            out_notifier: qos::notifier(node, &out_name)?,
            out_name,
            out_len,
        })
    }
}

/// What the dock process keeps between samples.
struct DockLoop<'n> {
    name: &'n str,
    input: InputCount,
    hop_compute: HopId,
    target: DockCheck,
    docked: KvShape,
    warmup: u64,
    /// The first sample has passed the dock check.
    checked: bool,
    bad_samples: u64,
}

impl DockLoop<'_> {
    /// One sample of the hub's cache: its docked view, written into a loaned sample and
    /// published (flagged `FRAME_REJECTED` where the sample could not be docked).
    fn step(
        &mut self,
        ports: &DockPorts,
        tm: &mut Telemetry,
        head: &mut dyn DockedHead,
        sample: iceoryx2::sample::Sample<Ipc, [f32], KvHeader>,
    ) -> Result<(), ServeError> {
        let name = self.name;
        let t_receive = monotonic_ns();
        let h: &KvHeader = sample.user_header();
        let measured = h.seq >= self.warmup;
        self.input.observe(tm, h, t_receive, measured);
        if !self.checked {
            self.target.dock(name, h, sample.payload().len(), head)?;
            self.checked = true;
        }
        let view = self.target.view(h, sample.payload(), head);
        let out = ports
            .out_pub
            .loan_slice_uninit(ports.out_len)
            .map_err(port_error("cannot loan a docked sample"))?;
        // SAFETY: the payload lies in shared memory the OS handed out zero-filled and that only
        // ever holds f32 values written by this publisher, so every element is an initialized
        // f32; `dock` then overwrites all of them, or the sample goes out flagged FRAME_REJECTED
        // and no head reads its payload.
        let mut out = unsafe { out.assume_init() };
        let rejected = match view {
            // A frame the hub refused goes on flagged, undocked.
            Ok(_) if h.frame_flags & FRAME_REJECTED != 0 => true,
            Ok(view) => match head.dock(&view, out.payload_mut()) {
                Ok(()) => false,
                Err(e) => {
                    tracing::warn!(head = name, seq = h.seq, "docking failed: {e}");
                    true
                }
            },
            Err(why) => {
                self.refuse(h, &why, tm, measured);
                true
            }
        };
        let oh: &mut KvHeader = out.user_header_mut();
        *oh = *h;
        oh.write_shape(&self.docked, KvDtype::F32);
        oh.abi_version = ABI_VERSION;
        if rejected {
            oh.frame_flags |= FRAME_REJECTED;
        }
        drop(sample);
        let t_publish = monotonic_ns();
        out.user_header_mut().t_kv_publish_ns = t_publish;
        match out.send() {
            Ok(_) => {
                if measured && !rejected {
                    tm.stats.published += 1;
                    tm.hops.record_span(self.hop_compute, t_receive, t_publish);
                }
                if let Err(e) = ports.out_notifier.notify() {
                    tracing::warn!("cannot wake the head: {e:?}");
                }
            }
            Err(e) => tracing::warn!(head = name, "publishing the docked view failed: {e:?}"),
        }
        Ok(())
    }

    /// Counts and logs a sample that cannot be read (three times, then every hundredth).
    fn refuse(&mut self, h: &KvHeader, why: &str, tm: &mut Telemetry, measured: bool) {
        self.bad_samples += 1;
        tm.stats.rejected += u64::from(measured);
        let n = self.bad_samples;
        if n <= 3 || n.is_multiple_of(100) {
            let name = self.name;
            tracing::warn!(
                head = name,
                seq = h.seq,
                "KV sample refused ({n} so far): {why}"
            );
        }
    }
}
