//! The sink of the heads' outputs: one subscriber per head (a shadow head's outputs go to
//! wamctl's recorder only), each output timed (`output.transport[NAME]`, `e2e[NAME]`,
//! `link.transport[NAME]`) and counted, and, where configured, written to the outputs file and
//! saved as a heatmap.

use crate::images::save_heatmap;
use crate::plan::Plan;
use crate::serve::ServeError;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use shm_types::qos::{self, ChannelQos, Ipc};
use shm_types::{HeadOutputHeader, OutputStatus};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use wam_runtime::{
    monotonic_ns, HopHistograms, HopId, PipelineConfig, ProcessStats, SeqTracker, Worker,
};

/// The transport of one head output's path (frame, KV and output hops together) from
/// differences of stamps of one clock each: the time from the frame's publish to the output's
/// arrival here (this host's clock), less the hub's time from receiving the frame to publishing
/// its KV (the hub's clock) and the head's from receiving the KV to publishing the output (the
/// head's clock). Hosts' clocks are not shared, so the one-way hops across a link cannot be
/// measured; their sum can. On one host it equals `frame.transport + kv.transport +
/// output.transport`.
pub fn link_transport_ns(h: &HeadOutputHeader, t_receive: u64) -> u64 {
    let path = t_receive.saturating_sub(h.t_frame_publish_ns);
    let hub = h.t_kv_publish_ns.saturating_sub(h.t_hub_receive_ns);
    let head = h.t_head_publish_ns.saturating_sub(h.t_head_receive_ns);
    path.saturating_sub(hub).saturating_sub(head)
}

/// One head's outputs: its subscriber, and its hops and counters.
pub struct HeadLink {
    pub name: String,
    sub: Subscriber<Ipc, [f32], HeadOutputHeader>,
    pub count: OutputCount,
}

/// A head's output hops and counters.
#[derive(Debug)]
pub struct OutputCount {
    /// `output.transport[NAME]`, where the head shares this host's clock.
    hop_transport: Option<HopId>,
    hop_e2e: HopId,
    /// `link.transport[NAME]`, where the head's path crosses the link (see [`link_transport_ns`]).
    hop_link: Option<HopId>,
    seq: SeqTracker,
    /// Outputs of measured frames.
    pub received: u64,
    /// An output of the last frame (or a later one) came.
    pub got_last: bool,
}

impl OutputCount {
    /// Registers head `name`'s hops: `same_clock`, it shares this host's clock; `over_link`, its
    /// path crosses the link.
    pub fn new(hops: &mut HopHistograms, name: &str, same_clock: bool, over_link: bool) -> Self {
        Self {
            hop_transport: same_clock.then(|| hops.hop(&format!("output.transport[{name}]"))),
            hop_e2e: hops.hop(&format!("e2e[{name}]")),
            hop_link: over_link.then(|| hops.hop(&format!("link.transport[{name}]"))),
            seq: SeqTracker::default(),
            received: 0,
            got_last: false,
        }
    }

    /// Counts head `name`'s output `h`, received at `t`: a measured frame's output is timed, a
    /// gap in the head's `out_seq` counts as `output.transport[NAME]` drops, and an output of the
    /// last frame ends the drain.
    pub fn observe(
        &mut self,
        name: &str,
        h: &HeadOutputHeader,
        t: u64,
        plan: &Plan,
        hops: &mut HopHistograms,
        stats: &mut ProcessStats,
    ) {
        if plan.measured(h.seq) {
            stats.received += 1;
            self.received += 1;
            if let Some(hop) = self.hop_transport {
                hops.record_span(hop, h.t_head_publish_ns, t);
            }
            hops.record_span(self.hop_e2e, h.t_intended_ns, t);
            if let Some(hop) = self.hop_link {
                hops.record(hop, link_transport_ns(h, t));
            }
        }
        let skipped = self.seq.observe(h.out_seq);
        if skipped > 0 {
            *stats
                .drops
                .entry(format!("output.transport[{name}]"))
                .or_default() += skipped;
        }
        if h.seq >= plan.last_seq {
            self.got_last = true;
        }
    }

    /// The measured frames of the `sent` that this head did not answer.
    pub fn missing(&self, sent: u64, warmup: u64) -> u64 {
        sent.saturating_sub(warmup).saturating_sub(self.received)
    }
}

/// Subscribes to every head's outputs (but a shadow head's), with the listeners of their events
/// for the serve loop.
pub fn open_links(
    worker: &Worker,
    hops: &mut HopHistograms,
) -> Result<(Vec<HeadLink>, Vec<Listener<Ipc>>), ServeError> {
    let (cfg, node, names) = (&worker.cfg, &worker.node, &worker.names);
    let out_qos = ChannelQos::head_output(cfg.pipeline.delivery);
    let mut links = Vec::new();
    let mut listeners = Vec::new();
    // A shadow head's outputs go to wamctl's recorder only, never to the producer.
    for h in cfg.heads.iter().filter(|h| h.shadow_of.is_none()) {
        let service = names.head_out(&h.name);
        let channel = qos::open_channel::<f32, HeadOutputHeader>(node, &service, &out_qos)?;
        let sub = qos::subscriber(&channel, &service, &out_qos)?;
        let same_clock = cfg.head_host(h) == cfg.producer_host();
        let over_link = cfg.head_is_remote(h) || cfg.producer_host() != cfg.hub_host();
        links.push(HeadLink {
            name: h.name.clone(),
            sub,
            count: OutputCount::new(hops, &h.name, same_clock, over_link),
        });
        listeners.push(qos::listener(node, &service)?);
    }
    Ok((links, listeners))
}

impl HeadLink {
    /// Takes every output waiting from this head: counted and timed, then kept in `outputs`.
    pub fn drain(
        &mut self,
        plan: &Plan,
        hops: &mut HopHistograms,
        stats: &mut ProcessStats,
        outputs: &mut Outputs,
    ) -> Result<(), ServeError> {
        while let Some(out) = self
            .sub
            .receive()
            .map_err(|source| ServeError::ReceiveOutput {
                head: self.name.clone(),
                source,
            })?
        {
            let t = monotonic_ns();
            let h = out.user_header();
            self.count.observe(&self.name, h, t, plan, hops, stats);
            outputs.keep(&self.name, h, t, out.payload())?;
        }
        Ok(())
    }
}

/// `[producer] heatmaps`: the directory where affordance heads' heatmaps are saved as PNG.
pub struct Heatmaps {
    dir: PathBuf,
    /// The affordance heads.
    heads: Vec<String>,
}

impl Heatmaps {
    /// Creates the directory (in the run directory), if one is configured.
    pub fn open(cfg: &PipelineConfig, run_dir: &Path) -> Result<Option<Self>, ServeError> {
        let Some(dir) = cfg.producer.heatmaps.as_ref().map(|d| run_dir.join(d)) else {
            return Ok(None);
        };
        std::fs::create_dir_all(&dir).map_err(|source| ServeError::HeatmapDir {
            path: dir.clone(),
            source,
        })?;
        let heads = cfg
            .heads
            .iter()
            .filter(|h| h.kind == "affordance")
            .map(|h| h.name.clone())
            .collect();
        Ok(Some(Self { dir, heads }))
    }

    /// Saves head `head`'s output `h` if it is an affordance head's good 2-D heatmap.
    fn save(&self, head: &str, h: &HeadOutputHeader, values: &[f32]) {
        let ok = h.status == OutputStatus::Ok as u32;
        if let (true, [gh, gw]) = (ok && self.heads.iter().any(|n| n == head), h.dims()) {
            // Opt-in debugging output: one small PNG per frame, off the hot path.
            let path = self.dir.join(format!("{head}-{:06}.png", h.seq));
            if let Err(e) = save_heatmap(&path, values, *gh as usize, *gw as usize, 16) {
                tracing::warn!("cannot save a heatmap: {e}");
            }
        }
    }
}

/// What is kept of the outputs beside their counts: `[producer] outputs` (one JSON line per
/// output) and `[producer] heatmaps`.
pub struct Outputs {
    jsonl: Option<BufWriter<File>>,
    heatmaps: Option<Heatmaps>,
}

impl Outputs {
    /// Creates the outputs file, if one is configured, in the run directory.
    pub fn open(
        cfg: &PipelineConfig,
        run_dir: &Path,
        heatmaps: Option<Heatmaps>,
    ) -> Result<Self, ServeError> {
        let jsonl = match &cfg.producer.outputs {
            None => None,
            Some(file) => {
                let path = run_dir.join(file);
                let f = File::create(&path)
                    .map_err(|source| ServeError::OutputsFile { path, source })?;
                Some(BufWriter::new(f))
            }
        };
        Ok(Self { jsonl, heatmaps })
    }

    /// Keeps head `head`'s output `h` (its `values`), received at `t`.
    fn keep(
        &mut self,
        head: &str,
        h: &HeadOutputHeader,
        t: u64,
        values: &[f32],
    ) -> Result<(), ServeError> {
        if let Some(maps) = &self.heatmaps {
            maps.save(head, h, values);
        }
        if let Some(w) = self.jsonl.as_mut() {
            let status = OutputStatus::from_u32(h.status).map_or("unknown", |s| s.name());
            let line = serde_json::json!({
                "head": head, "seq": h.seq, "status": status, "shape": h.dims(),
                "kv_bytes_read": h.kv_bytes_read, "e2e_us": (t.saturating_sub(h.t_intended_ns)) as f64 / 1e3,
                "values": values,
            });
            writeln!(w, "{line}").map_err(ServeError::WriteOutputs)?;
        }
        Ok(())
    }

    /// Flushes the outputs file.
    pub fn finish(self) -> Result<(), ServeError> {
        if let Some(mut w) = self.jsonl {
            w.flush().map_err(ServeError::WriteOutputs)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn plan(warmup: u64, total: u64) -> Plan {
        let text = format!("[pipeline]\nwarmup_frames = {warmup}\n[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n[frames]\nlatent_size = [1, 4, 4]\n[heads.a]\nkind = \"checksum\"\n");
        let cfg = PipelineConfig::parse(&text, Path::new("sink.toml")).unwrap();
        Plan::new(&cfg, Some(total - warmup), None, None)
    }

    /// An output of frame `seq` (the head's `out_seq`-th) along a path of 1 ms per hop, the hub
    /// and the head taking 10 ms each.
    fn output(seq: u64, out_seq: u64) -> HeadOutputHeader {
        let t0 = 1_000 * MS + seq * 100 * MS;
        HeadOutputHeader {
            seq,
            out_seq,
            t_intended_ns: t0,
            t_frame_publish_ns: t0 + MS,
            t_hub_receive_ns: t0 + 2 * MS,
            t_kv_publish_ns: t0 + 12 * MS,
            t_head_receive_ns: t0 + 13 * MS,
            t_head_publish_ns: t0 + 23 * MS,
            ..HeadOutputHeader::default()
        }
    }

    #[test]
    fn the_link_transport_is_the_path_less_both_computes() {
        let h = output(0, 0);
        let t = h.t_head_publish_ns + MS;
        assert_eq!(link_transport_ns(&h, t), 3 * MS);
        // Another host's clock far ahead or behind: never an underflow.
        let skewed = HeadOutputHeader {
            t_frame_publish_ns: t + 50 * MS,
            ..h
        };
        assert_eq!(link_transport_ns(&skewed, t), 0);
    }

    /// Warm-up outputs are neither counted nor timed, but their `out_seq` still counts gaps; the
    /// last frame's output ends the drain; a head's missing outputs are the measured frames sent
    /// less those it answered.
    #[test]
    fn outputs_are_counted_timed_and_their_gaps_dropped() {
        let plan = plan(2, 6);
        let mut hops = HopHistograms::create(None, "producer").unwrap();
        let mut stats = ProcessStats::default();
        let mut c = OutputCount::new(&mut hops, "a", true, true);
        let (e2e, transport, link) = (c.hop_e2e, c.hop_transport.unwrap(), c.hop_link.unwrap());
        for (seq, out_seq) in [(0, 0), (1, 1), (2, 2), (4, 4)] {
            let h = output(seq, out_seq);
            c.observe(
                "a",
                &h,
                h.t_head_publish_ns + MS,
                &plan,
                &mut hops,
                &mut stats,
            );
        }
        assert_eq!((c.received, stats.received), (2, 2));
        assert_eq!(hops.histogram(e2e).len(), 2);
        let p = hops.histogram(e2e).value_at_quantile(1.0);
        assert!(hops.histogram(e2e).equivalent(p, 24 * MS), "{p}");
        assert!(hops
            .histogram(transport)
            .equivalent(hops.histogram(transport).max(), MS));
        assert!(hops
            .histogram(link)
            .equivalent(hops.histogram(link).max(), 3 * MS));
        assert_eq!(stats.drops.get("output.transport[a]"), Some(&1));
        assert!(!c.got_last);
        assert_eq!(c.missing(5, plan.warmup), 1);
        let last = output(5, 5);
        c.observe(
            "a",
            &last,
            last.t_head_publish_ns,
            &plan,
            &mut hops,
            &mut stats,
        );
        assert!(c.got_last);
        assert_eq!(c.missing(6, plan.warmup), 1);
        assert_eq!(c.missing(1, plan.warmup), 0);
    }
}
