//! The iceoryx2 publish measurements that several suites share: [`IceoryxHop`], one service with
//! its publisher, notifier and reader processes ([`super::reader`]), timing one message at a time
//! ([`Cell`] collects them), and the hub-side figures built on it that `transport`, `head`, `kv`
//! and `fanout` print.
//!
//! The fan-out figure ([`fan_out`]): what one frame's publish costs the hub at the paper cache's
//! size (loan, its stores of the whole cache into the sample, `send()`, notify) with 1 and with 4
//! docked readers, and its two reader-dependent parts on their own: `send()` (one offset per
//! reader queue) and the event notification (one per reader); [`fan_out_control`] is its A/A
//! control. [`publish_by_dtype`]: the same publish at the paper shape in each cache dtype.

use super::reader::{sentinel, Mode, ReaderProcess};
use anyhow::{anyhow, Result};
use shm_types::qos::{self, ChannelQos};
use shm_types::{Delivery, KvHeader};
use std::time::Duration;
use wam_runtime::{monotonic_ns, StopFlag};

/// Bytes in a megabyte (the suites' MB).
pub(super) const MB: usize = 1_000_000;

/// Latencies of one (transport, size) cell, in ns, plus the publisher-side send cost.
pub(super) struct Cell {
    pub(super) hops: Vec<u64>,
    /// Publisher side: handing the payload to the transport (`send()`, `write_all`).
    pub(super) send: Vec<u64>,
    /// Publisher side: waking the readers (iceoryx2 event); empty for the sockets.
    pub(super) notify: Vec<u64>,
    /// Publisher side, iceoryx2: loan → written → sent → readers woken.
    pub(super) publish: Vec<u64>,
}

/// Pause between messages (outside the timed span), so that a WaitSet reader is asleep when the
/// next one comes, as it is between frames in deployment.
pub(super) const GAP: Duration = Duration::from_millis(2);

/// One iceoryx2 hop set up for repeated use: the service, its publisher and notifier, and the
/// reader processes.
pub(super) struct IceoryxHop {
    len: usize,
    pub(super) warmup: usize,
    publisher: iceoryx2::port::publisher::Publisher<shm_types::qos::Ipc, [f32], KvHeader>,
    notifier: iceoryx2::port::notifier::Notifier<shm_types::qos::Ipc>,
    readers: Vec<ReaderProcess>,
    // Dropped last: the ports above belong to it.
    _node: iceoryx2::node::Node<shm_types::qos::Ipc>,
}

/// What one message writes into its sample before the send.
#[derive(Clone, Copy)]
pub(super) enum Fill<'a> {
    /// Only the two values the reader checks: a payload's contents do not matter to the
    /// transport, and writing 144 MB just before the send would charge its cache write-back to
    /// the hop (in the hub that cost belongs to the compute that fills it).
    Ends,
    /// The whole payload as `dtype` values, `layer` stored again and again (the hub writes one
    /// layer's K and V at a time).
    Layers {
        dtype: shm_types::KvDtype,
        layer: &'a [f32],
    },
}

/// One message's timings, ns.
pub(super) struct Once {
    hop: u64,
    send: u64,
    notify: u64,
    publish: u64,
}

impl IceoryxHop {
    /// `readers` reader processes on a service whose pool is sized for `pool_readers`.
    pub(super) fn new(
        mode: Mode,
        len: usize,
        readers: usize,
        pool_readers: usize,
        tag: &str,
    ) -> Result<Self> {
        let name = format!("wam-bench-{}-{tag}/kv", std::process::id());
        let node = wam_runtime::process::create_node("bench-publisher")?;
        let q = ChannelQos::new(Delivery::Latest, pool_readers.max(readers));
        let ch = qos::open_channel::<f32, KvHeader>(&node, &name, &q)?;
        let stop = StopFlag::manual();
        let publisher = qos::publisher(&ch, &name, len, &q, stop.shared())?;
        let notifier = qos::notifier(&node, &name)?;
        let mut spawned = (0..readers)
            .map(|_| ReaderProcess::spawn(mode, &name, len, pool_readers.max(readers)))
            .collect::<Result<Vec<_>>>()?;
        for p in &mut spawned {
            p.wait_ready()?;
        }
        // Let the subscribers connect before the first sample (no history).
        std::thread::sleep(Duration::from_millis(100));
        Ok(Self {
            len,
            // Every pool sample's first use page-faults its pages in: warm up through the pool.
            warmup: q.pool_samples() + 2,
            publisher,
            notifier,
            readers: spawned,
            _node: node,
        })
    }

    /// One message, its payload written as `fill` says.
    pub(super) fn once(&mut self, k: u64, fill: Fill<'_>) -> Result<Once> {
        let len = self.len;
        // Readers sleep between frames in deployment (10 Hz): let them fall asleep here too.
        std::thread::sleep(GAP);
        let t_loan = monotonic_ns();
        let sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| anyhow!("loan: {e:?}"))?;
        let mut sample = sample;
        let p = sample.payload_mut();
        p[0].write(0.0);
        p[len - 1].write(0.0);
        // SAFETY: the data segment is a shared-memory mapping that the OS zero-fills, and earlier
        // samples only ever stored f32 storage words in it, so every element already holds
        // initialized bytes, and any bit pattern is a valid f32.
        let mut sample = unsafe { sample.assume_init() };
        if let Fill::Layers { dtype, layer } = fill {
            // The fan-out figure: the hub's whole publish, its stores into the sample included,
            // made as the hub makes them on the machine's cores: one layer's K and V at a time
            // from a cache-warm f32 buffer, rounded by `store_bf16_par` for bf16 (as
            // `models::wan` does), copied in parallel for f32 (the products' stores).
            let values = len * 4 / dtype.size();
            let mut kv = shm_types::KvValuesMut::from_words(sample.payload_mut(), dtype, values)
                .ok_or_else(|| anyhow!("a sample of {len} words is not {values} {dtype} values"))?;
            let par = kernels::par(wam_runtime::process::available_cores().len());
            for at in (0..values).step_by(layer.len()) {
                let n = layer.len().min(values - at);
                match &mut kv {
                    shm_types::KvValuesMut::F32(v) => {
                        use rayon::prelude::*;
                        let piece = (1 << 15).min(n);
                        v[at..at + n]
                            .par_chunks_mut(piece)
                            .zip(layer[..n].par_chunks(piece))
                            .for_each(|(d, s)| d.copy_from_slice(s));
                    }
                    shm_types::KvValuesMut::Bf16(v) => {
                        kernels::bf16::store_bf16_par(&layer[..n], &mut v[at..at + n], par)
                    }
                }
            }
        }
        let p = sample.payload_mut();
        p[0] = sentinel(k);
        p[len - 1] = -sentinel(k);
        sample.user_header_mut().seq = k;
        let t0 = monotonic_ns();
        sample.user_header_mut().t_kv_publish_ns = t0;
        sample.send().map_err(|e| anyhow!("send: {e:?}"))?;
        let t_sent = monotonic_ns();
        self.notifier
            .notify()
            .map_err(|e| anyhow!("notify: {e:?}"))?;
        let t_notified = monotonic_ns();
        let mut worst = 0;
        for p in &mut self.readers {
            worst = worst.max(p.hop_ns()?);
        }
        Ok(Once {
            hop: worst,
            send: t_sent - t0,
            notify: t_notified - t_sent,
            publish: t_notified - t_loan,
        })
    }
}

impl Cell {
    pub(super) fn push(&mut self, o: Once) {
        self.hops.push(o.hop);
        self.send.push(o.send);
        self.notify.push(o.notify);
        self.publish.push(o.publish);
    }

    pub(super) fn new() -> Self {
        Self {
            hops: Vec::new(),
            send: Vec::new(),
            notify: Vec::new(),
            publish: Vec::new(),
        }
    }
}

/// The `q` quantile of `v` (nearest rank).
pub(super) fn quantile(v: &[u64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_unstable();
    s[((s.len() - 1) as f64 * q).round() as usize] as f64
}

/// The hub's publish cost at the paper's cache size with 1 and with 4 docked readers.
#[derive(Debug, serde::Serialize)]
pub struct FanOut {
    /// Readers of the second set-up (4; 1 for the A/A control).
    pub readers: usize,
    pub size_mb: f64,
    pub iters: usize,
    /// Median publish with 1 and with 4 readers: loan, write the whole cache into the sample (the
    /// hub's stores), `send()`, notify; what one frame's publish costs the hub.
    pub one_us: f64,
    pub four_us: f64,
    /// Median over the message pairs of (publish with 4) / (publish with 1) − 1, in percent.
    pub change_pct: f64,
    /// The same from the two medians (moved by drift between the messages of a pair's run).
    pub change_of_medians_pct: f64,
    /// Its parts that depend on the readers: `send()` and the event notification.
    pub send_one_us: f64,
    pub send_four_us: f64,
    pub notify_one_us: f64,
    pub notify_four_us: f64,
    pub hop_one_us: f64,
    pub hop_four_worst_us: f64,
}

impl FanOut {
    /// One line: both medians, the change (paired and between the medians), and the parts.
    pub fn summary(&self) -> String {
        format!(
            "median {:.0} us with 1 docked head, {:.0} us with {}: {:+.1} % over the message pairs ({:+.1} % between the medians; target within 5 %); of it send {:.2} / {:.2} us, notify {:.1} / {:.1} us",
            self.one_us,
            self.four_us,
            self.readers,
            self.change_pct,
            self.change_of_medians_pct,
            self.send_one_us,
            self.send_four_us,
            self.notify_one_us,
            self.notify_four_us
        )
    }
}

/// The hub's publish at the paper shape (30 layers x 98 tokens x 3072 channels, K and V) in
/// both cache dtypes, messages alternating: loan, store every layer's K and V from a cache-warm
/// one-layer f32 buffer (copied for f32, rounded for bf16), send, notify; one reader each.
#[derive(Debug, serde::Serialize)]
pub struct PublishByDtype {
    pub values: usize,
    pub iters: usize,
    pub f32_mb: f64,
    pub bf16_mb: f64,
    pub f32_us: f64,
    pub bf16_us: f64,
    /// Median over the message pairs of bf16's publish over f32's (target at most 0.55).
    pub bf16_over_f32: f64,
}

impl PublishByDtype {
    pub fn summary(&self) -> String {
        format!(
            "hub publish at the paper shape (loan, store every layer, send, notify): f32 {:.1} MB median {:.0} us, bf16 {:.1} MB median {:.0} us: bf16 takes {:.2}x the f32 time over the message pairs (target <= 0.55x)",
            self.f32_mb, self.f32_us, self.bf16_mb, self.bf16_us, self.bf16_over_f32
        )
    }
}

/// Values of the paper cache's K and V (30 layers x 2 x 98 tokens x 3072 channels), and one
/// layer's K and V as the hub holds them in f32 before storing them.
fn paper_cache_and_layer() -> (usize, Vec<f32>) {
    let (layers, tokens, dim) = (30, 98, 3072);
    let layer = (0..2 * tokens * dim)
        .map(|i| ((i % 977) as f32 * 0.013).sin())
        .collect();
    (layers * 2 * tokens * dim, layer)
}

pub fn publish_by_dtype() -> Result<PublishByDtype> {
    use shm_types::KvDtype;
    let (values, layer) = paper_cache_and_layer();
    let iters = 60;
    let dtypes = KvDtype::ALL;
    let mut set_ups = Vec::new();
    for dtype in dtypes {
        let tag = format!("pub-{dtype}");
        set_ups.push(IceoryxHop::new(
            Mode::ZeroCopyWaitset,
            dtype.words(values),
            1,
            4,
            &tag,
        )?);
    }
    let warmup = set_ups.iter().map(|h| h.warmup).max().unwrap_or(0);
    let mut cells = [Cell::new(), Cell::new()];
    for k in 0..(warmup + iters) as u64 {
        // Each dtype goes first in every other pair.
        let order = if k % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let fill = Fill::Layers {
                dtype: dtypes[i],
                layer: &layer,
            };
            let o = set_ups[i].once(k, fill)?;
            if k as usize >= warmup {
                cells[i].push(o);
            }
        }
    }
    let med = |v: &[u64]| quantile(v, 0.5) / 1e3;
    let mut pairs: Vec<f64> = cells[1]
        .publish
        .iter()
        .zip(&cells[0].publish)
        .map(|(&b, &a)| b as f64 / a.max(1) as f64)
        .collect();
    pairs.sort_by(f64::total_cmp);
    Ok(PublishByDtype {
        values,
        iters,
        f32_mb: (values * 4) as f64 / MB as f64,
        bf16_mb: (values * 2) as f64 / MB as f64,
        f32_us: med(&cells[0].publish),
        bf16_us: med(&cells[1].publish),
        bf16_over_f32: pairs[pairs.len() / 2],
    })
}

pub fn fan_out() -> Result<FanOut> {
    fan_out_between(4)
}

/// The same measurement with 1 reader on both sides: an A/A control, whose change is the noise
/// floor of [`fan_out`]'s (two services' pools lie in different physical memory, which moves a
/// 72 MB copy by a few percent either way).
pub fn fan_out_control() -> Result<FanOut> {
    fan_out_between(1)
}

/// Publish with 1 reader against publish with `readers` (on pools of the same size), messages
/// alternating, both written from one source buffer.
fn fan_out_between(readers: usize) -> Result<FanOut> {
    // The paper cache in the pipeline's default dtype (bf16: 36.1 MB), stored layer by layer as
    // the hub stores it.
    let dtype = shm_types::KvDtype::default();
    let (values, layer) = paper_cache_and_layer();
    let len = dtype.words(values);
    let iters = 100;
    // Both set-ups at once, messages alternating between them: drift in the machine's state
    // (memory bandwidth, the other tenants of the VM) lands on both alike.
    // The same pool for both (sized for 4 readers), so that only the number of readers differs.
    let mut one_hop = IceoryxHop::new(Mode::ZeroCopyWaitset, len, 1, 4, "fan1")?;
    let mut other_hop = IceoryxHop::new(Mode::ZeroCopyWaitset, len, readers, 4, "fan4")?;
    let full = Fill::Layers {
        dtype,
        layer: &layer,
    };
    let warmup = one_hop.warmup.max(other_hop.warmup);
    let (mut one, mut four) = (Cell::new(), Cell::new());
    for k in 0..(warmup + iters) as u64 {
        let (a, b) = if k % 2 == 0 {
            let a = one_hop.once(k, full)?;
            (a, other_hop.once(k, full)?)
        } else {
            let b = other_hop.once(k, full)?;
            (one_hop.once(k, full)?, b)
        };
        if k as usize >= warmup {
            one.push(a);
            four.push(b);
        }
    }
    let med = |v: &[u64]| quantile(v, 0.5) / 1e3;
    let (a, b) = (med(&one.publish), med(&four.publish));
    // Message k of each set-up ran back to back: their ratio sees one machine state, so the
    // median of the pairs' ratios is not moved by drift over the run (the VM's memory
    // bandwidth swings by 2x within minutes), where the ratio of the two medians is.
    let mut pairs: Vec<f64> = one
        .publish
        .iter()
        .zip(&four.publish)
        .map(|(&x, &y)| y as f64 / x.max(1) as f64)
        .collect();
    pairs.sort_by(f64::total_cmp);
    let paired = pairs[pairs.len() / 2];
    Ok(FanOut {
        readers,
        size_mb: (values * dtype.size()) as f64 / MB as f64,
        iters,
        one_us: a,
        four_us: b,
        change_pct: 100.0 * (paired - 1.0),
        change_of_medians_pct: 100.0 * (b - a) / a,
        send_one_us: med(&one.send),
        send_four_us: med(&four.send),
        notify_one_us: med(&one.notify),
        notify_four_us: med(&four.notify),
        hop_one_us: med(&one.hops),
        hop_four_worst_us: med(&four.hops),
    })
}
