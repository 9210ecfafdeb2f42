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
use shm_types::abi::FRAME_REJECTED;
use shm_types::qos::{self, ChannelQos};
use shm_types::{KvDtype, KvHeader, ABI_VERSION};
use wam_runtime::config::dock_process_name;
use wam_runtime::{monotonic_ns, process, serve_loop, Step, Telemetry, Worker};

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
    let expected = *head.expected_kv();
    let docked = head.docked_shape().ok_or_else(|| ServeError::NoDockAtHub {
        head: name.to_string(),
        kind: head.kind(),
    })?;
    let delivery = cfg.pipeline.delivery;
    let kv_qos = ChannelQos::new(delivery, cfg.heads.len());
    let kv = qos::open_channel::<f32, KvHeader>(&node, &names.kv(), &kv_qos)?;
    let kv_sub = qos::subscriber(&kv, &names.kv(), &kv_qos)?;
    let kv_listener = qos::listener(&node, &names.kv())?;
    let out_name = names.head_docked(name);
    let out_qos = ChannelQos::docked(delivery);
    let out_channel = qos::open_channel::<f32, KvHeader>(&node, &out_name, &out_qos)?;
    let out_layout = docked.layout();
    let out_len = out_layout.total_len();
    let out_pub = qos::publisher(&out_channel, &out_name, out_len, &out_qos, stop.shared())?;
    let out_notifier = qos::notifier(&node, &out_name)?;

    let mut tm = Telemetry::new(Some(&run_dir), &process_name)?;
    let mut input = InputCount::new(
        Some(tm.hops.hop(&format!("kv.transport[{name}]"))),
        format!("kv.transport[{name}]"),
    );
    let hop_compute = tm.hops.hop(&format!("dock.compute[{name}]"));
    let target = DockCheck::new(expected);
    let warmup = cfg.pipeline.warmup_frames;
    let mut checked = false;
    let mut bad_samples: u64 = 0;
    tracing::info!(
        head = name,
        "docking beside the hub: {expected} in, {} MB of docked view out per frame on {out_name}",
        (out_len * 4) as f64 / 1e6
    );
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
                let h: &KvHeader = sample.user_header();
                let measured = h.seq >= warmup;
                input.observe(&mut tm, h, t_receive, measured);
                if !checked {
                    target.dock(name, h, sample.payload().len(), head)?;
                    checked = true;
                }
                let view = target.view(h, sample.payload(), head);
                let out = out_pub
                    .loan_slice_uninit(out_len)
                    .map_err(port_error("cannot loan a docked sample"))?;
                // SAFETY: the payload lies in shared memory the OS handed out zero-filled and that
                // only ever holds f32 values written by this publisher, so every element is an
                // initialized f32; `dock` then overwrites all of them, or the sample goes out
                // flagged FRAME_REJECTED and no head reads its payload.
                let mut out = unsafe { out.assume_init() };
                let mut rejected = h.frame_flags & FRAME_REJECTED != 0;
                if let (Ok(view), false) = (&view, rejected) {
                    let (head, payload) = (&mut *head, out.payload_mut());
                    if let Err(e) = head.dock(view, payload) {
                        tracing::warn!(head = name, seq = h.seq, "docking failed: {e}");
                        rejected = true;
                    }
                } else if let Err(why) = &view {
                    bad_samples += 1;
                    rejected = true;
                    tm.stats.rejected += u64::from(measured);
                    if bad_samples <= 3 || bad_samples.is_multiple_of(100) {
                        tracing::warn!(
                            head = name,
                            seq = h.seq,
                            "KV sample refused ({bad_samples} so far): {why}"
                        );
                    }
                }
                let oh: &mut KvHeader = out.user_header_mut();
                *oh = *h;
                oh.write_shape(&docked, KvDtype::F32);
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
                            tm.hops.record_span(hop_compute, t_receive, t_publish);
                        }
                        if let Err(e) = out_notifier.notify() {
                            tracing::warn!("cannot wake the head: {e:?}");
                        }
                    }
                    Err(e) => {
                        tracing::warn!(head = name, "publishing the docked view failed: {e:?}")
                    }
                }
            }
            tm.tick();
            // Before the first sample, look every millisecond (a lossless publisher finding the
            // queue of a subscriber that has not attached yet drops the sample).
            let wait = if checked { 200 } else { 1 };
            Ok(Step::Wait(std::time::Duration::from_millis(wait)))
        },
    );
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
