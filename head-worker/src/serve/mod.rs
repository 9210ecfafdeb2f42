//! The process around every docked head: dock check, zero-copy KV view, output loaned from shared
//! memory, hop timing, drops, counters. A head only implements [`crate::head::DockedHead`]; any
//! crate can run its own head as a docked process with [`run_head`].
//!
//! - this file: [`run_head`], its errors, the dock check ([`DockCheck`]) and the input counters;
//! - `head_loop.rs`: the head's ports and its loop, phase by phase (a sample in, the handover,
//!   the view, the forward, the output's header, the publish, the idle wait);
//! - `start.rs`: [`serve`], what `head-worker serve` does;
//! - `swap.rs`: the swap service between a serving process and the one `wamctl head swap` starts.

use crate::head::DockedHead;
use shm_types::qos::ChannelError;
use shm_types::{KvCacheView, KvDtype, KvHeader, KvShape, ABI_VERSION};
use wam_runtime::config::head_process_name;
use wam_runtime::wait::LoopError;
use wam_runtime::{process, serve_loop, HopId, SeqTracker, Telemetry, Worker};

mod head_loop;
mod start;
mod swap;

pub use start::serve;

use head_loop::{HeadLoop, HeadPorts};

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
    /// `[hub] external = true`: the hub's own hops (`frame.transport`, `hub.queue`,
    /// `hub.compute`), from the stamps the external hub writes into the KV header, recorded by
    /// the pipeline's first head (no hub process of the runtime records them).
    external_hub: Option<[HopId; 3]>,
}

impl InputCount {
    pub(crate) fn new(hop: Option<HopId>, drops_key: String) -> Self {
        Self {
            hop,
            drops_key,
            seq: SeqTracker::default(),
            external_hub: None,
        }
    }

    /// Also records the external hub's hops ([`InputCount::external_hub`]).
    pub(crate) fn record_external_hub(&mut self, hops: &mut wam_runtime::HopHistograms) {
        self.external_hub = Some([
            hops.hop("frame.transport"),
            hops.hop("hub.queue"),
            hops.hop("hub.compute"),
        ]);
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
            if let Some([transport, queue, compute]) = self.external_hub {
                tm.hops
                    .record_span(transport, h.t_frame_publish_ns, h.t_hub_receive_ns);
                tm.hops
                    .record_span(queue, h.t_hub_receive_ns, h.t_hub_start_ns);
                tm.hops
                    .record_span(compute, h.t_hub_start_ns, h.t_kv_publish_ns);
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
        takeover,
        cfg,
        names,
        stop,
        run_dir,
        node,
    } = worker;
    let ports = HeadPorts::open(name, &*head, &cfg, &names, &node, &stop)?;
    let mut state = HeadLoop::new(name, head, &cfg, &run_dir, takeover, &ports)?;
    process::mark_ready(&run_dir, &head_process_name(name))?;
    let result = serve_loop(&[&ports.kv_listener], cfg.pipeline.wakeup, &stop, || {
        state.step(&ports)
    });
    state.finish(result.map_err(|e| match e {
        LoopError::Step(e) => e,
        LoopError::WaitSet(w) => ServeError::WaitSet(w),
    }))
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
