//! Per-hop latency recording into HDR histograms, written as HdrHistogram interval logs.
//!
//! Each process records the hops whose end it observes (docs/design.md §3) into one histogram per hop
//! (ns, 3 significant digits, 1 ns .. 60 s), and appends one interval per hop to
//! `<run_dir>/hist/<process>.hlog` about once a second and at exit, tagged with the hop name.
//! A process that dies leaves everything up to its last flush. Recording never allocates.

use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::Histogram;
use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Highest value a histogram tracks: 60 s in ns.
pub const MAX_TRACKABLE_NS: u64 = 60_000_000_000;

/// A new histogram with the runtime's bounds.
pub fn new_histogram() -> Histogram<u64> {
    let mut h = Histogram::new_with_bounds(1, MAX_TRACKABLE_NS, 3)
        .expect("static histogram bounds are valid");
    // The counts come zeroed from the allocator, their pages mapped only when first written;
    // writing them all now makes the histogram resident at start-up, so that a long run does not
    // show buckets filling for the first time as memory growth.
    h.clear();
    h
}

/// Index of a hop registered with [`HopHistograms::hop`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HopId(usize);

/// One hop's name and the histogram of its current interval.
pub type NamedHistograms = Vec<(String, Histogram<u64>)>;

/// The interval log file of one process start, and what writing it needs.
pub struct IntervalLog {
    path: PathBuf,
    header_written: bool,
    serializer: V2DeflateSerializer,
}

impl IntervalLog {
    /// Appends one interval (`start` .. `end`) per non-empty hop.
    pub fn write(
        &mut self,
        hops: &NamedHistograms,
        start: SystemTime,
        end: SystemTime,
    ) -> std::io::Result<()> {
        if hops.iter().all(|(_, h)| h.is_empty()) && self.header_written {
            return Ok(());
        }
        let mut file = OpenOptions::new()
            .append(true)
            .create(true)
            .open(&self.path)?;
        let mut buf = Vec::new();
        {
            let mut builder = IntervalLogWriterBuilder::new();
            if !self.header_written {
                builder.with_start_time(start);
                builder.add_comment("wam-runtime hop latencies in ns; one tag per hop");
            }
            let mut writer = builder.begin_log_with(&mut buf, &mut self.serializer)?;
            let from = start.duration_since(UNIX_EPOCH).unwrap_or_default();
            let length = end.duration_since(start).unwrap_or_default();
            for (name, h) in hops {
                if !h.is_empty() {
                    writer
                        .write_histogram(h, from, length, Tag::new(name))
                        .map_err(|e| std::io::Error::other(format!("{e}")))?;
                }
            }
        }
        file.write_all(&buf)?;
        file.flush()?;
        self.header_written = true;
        Ok(())
    }
}

/// The histograms of one process.
pub struct HopHistograms {
    hops: NamedHistograms,
    interval_start: SystemTime,
    /// `None` in memory, or once [`HopHistograms::take_log`] handed it to a writer thread.
    log: Option<IntervalLog>,
    stem: Option<String>,
}

impl HopHistograms {
    /// Records into `<run_dir>/hist/<process>.hlog` (`None`: keep in memory only).
    pub fn create(run_dir: Option<&Path>, process: &str) -> std::io::Result<Self> {
        let path = match run_dir {
            Some(dir) => {
                let hist = dir.join("hist");
                std::fs::create_dir_all(&hist)?;
                // One log per start: a restarted process writes `<process>.1.hlog`, ... so that
                // nothing its predecessor recorded is lost; the report merges them all.
                let mut p = hist.join(format!("{process}.hlog"));
                let mut n = 0;
                while p.exists() {
                    n += 1;
                    p = hist.join(format!("{process}.{n}.hlog"));
                }
                std::fs::write(&p, b"")?;
                Some(p)
            }
            None => None,
        };
        let stem = path.as_ref().and_then(|p| {
            p.file_name()?
                .to_str()?
                .strip_suffix(".hlog")
                .map(str::to_string)
        });
        Ok(Self {
            hops: Vec::new(),
            interval_start: SystemTime::now(),
            log: path.map(|path| IntervalLog {
                path,
                header_written: false,
                serializer: V2DeflateSerializer::new(),
            }),
            stem,
        })
    }

    /// The file stem of this start's log (`head-a`, `head-a.1`, ...): the counters of the same
    /// start use it too, so that a restart never overwrites what its predecessor counted.
    pub fn instance_stem(&self) -> Option<String> {
        self.stem.clone()
    }

    /// Registers a hop at start-up. Names must be valid tags (no spaces or commas).
    pub fn hop(&mut self, name: &str) -> HopId {
        assert!(
            Tag::new(name).is_some(),
            "hop name {name:?} is not a valid interval-log tag"
        );
        if let Some(i) = self.hops.iter().position(|(n, _)| n == name) {
            return HopId(i);
        }
        self.hops.push((name.to_string(), new_histogram()));
        HopId(self.hops.len() - 1)
    }

    /// Records one latency in ns (clamped to the trackable range).
    #[inline]
    pub fn record(&mut self, hop: HopId, ns: u64) {
        let h = &mut self.hops[hop.0].1;
        h.saturating_record(ns.clamp(1, MAX_TRACKABLE_NS));
    }

    /// Records `to - from`, or 0 when the clocks disagree (never on one host with CLOCK_MONOTONIC).
    #[inline]
    pub fn record_span(&mut self, hop: HopId, from_ns: u64, to_ns: u64) {
        self.record(hop, to_ns.saturating_sub(from_ns));
    }

    /// The current interval's histogram of a hop.
    pub fn histogram(&self, hop: HopId) -> &Histogram<u64> {
        &self.hops[hop.0].1
    }

    /// Appends one interval per non-empty hop to the log and starts new intervals (on this
    /// thread; [`crate::telemetry::Telemetry`] writes on a thread of its own instead).
    pub fn flush(&mut self) -> std::io::Result<()> {
        let now = SystemTime::now();
        let Some(log) = &mut self.log else {
            return Ok(());
        };
        log.write(&self.hops, self.interval_start, now)?;
        for (_, h) in &mut self.hops {
            h.reset();
        }
        self.interval_start = now;
        Ok(())
    }

    /// Hands the log file to a writer (`None` in memory): from then on the caller writes the
    /// intervals it takes with [`HopHistograms::swap_interval`].
    pub fn take_log(&mut self) -> Option<IntervalLog> {
        self.log.take()
    }

    /// Ends the current interval: its histograms go into `spare` (which must hold the same hops,
    /// emptied) and recording goes on into `spare`'s old ones, with no allocation. Returns the
    /// interval's start and end.
    pub fn swap_interval(&mut self, spare: &mut NamedHistograms) -> (SystemTime, SystemTime) {
        let now = SystemTime::now();
        std::mem::swap(&mut self.hops, spare);
        let start = std::mem::replace(&mut self.interval_start, now);
        (start, now)
    }

    /// An empty set of these hops, to swap with (allocates: at start-up, or when hops
    /// were added since).
    pub fn empty_like(&self) -> NamedHistograms {
        self.hops
            .iter()
            .map(|(n, _)| (n.clone(), new_histogram()))
            .collect()
    }

    /// Whether `set` holds exactly these hops, in order.
    pub fn same_hops(&self, set: &NamedHistograms) -> bool {
        set.len() == self.hops.len() && set.iter().zip(&self.hops).all(|(a, b)| a.0 == b.0)
    }
}

/// Reads every tagged interval of an interval log and merges them per tag.
pub fn read_interval_log(bytes: &[u8]) -> Result<Vec<(String, Histogram<u64>)>, String> {
    use base64::Engine;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    use hdrhistogram::serialization::Deserializer;
    let mut out: Vec<(String, Histogram<u64>)> = Vec::new();
    let mut de = Deserializer::new();
    for entry in IntervalLogIterator::new(bytes) {
        let entry = entry.map_err(|e| format!("malformed interval log: {e:?}"))?;
        let LogEntry::Interval(ilh) = entry else {
            continue;
        };
        let tag = ilh
            .tag()
            .map(|t| t.as_str().to_string())
            .unwrap_or_default();
        let raw = base64::engine::general_purpose::STANDARD
            .decode(ilh.encoded_histogram())
            .map_err(|e| format!("bad base64 in interval log: {e}"))?;
        let h: Histogram<u64> = de
            .deserialize(&mut raw.as_slice())
            .map_err(|e| format!("bad histogram in interval log: {e:?}"))?;
        match out.iter_mut().find(|(n, _)| *n == tag) {
            Some((_, acc)) => acc
                .add(&h)
                .map_err(|e| format!("cannot merge histograms: {e:?}"))?,
            None => {
                let mut acc = new_histogram();
                acc.add(&h)
                    .map_err(|e| format!("cannot merge histograms: {e:?}"))?;
                out.push((tag, acc));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_round_trip_through_the_log() {
        let dir = std::env::temp_dir().join(format!("wam-rec-{}", std::process::id()));
        let mut r = HopHistograms::create(Some(&dir), "p").unwrap();
        let a = r.hop("kv.transport[a]");
        let b = r.hop("hub.compute");
        for v in 1..=100u64 {
            r.record(a, v * 1000);
        }
        r.flush().unwrap();
        r.record(a, 5_000_000);
        r.record(b, 42);
        r.flush().unwrap();
        let bytes = std::fs::read(dir.join("hist/p.hlog")).unwrap();
        let merged = read_interval_log(&bytes).unwrap();
        let get = |n: &str| merged.iter().find(|(t, _)| t == n).unwrap().1.clone();
        let ha = get("kv.transport[a]");
        assert_eq!(ha.len(), 101);
        assert!(ha.max() >= 4_990_000 && ha.max() <= 5_010_000);
        assert_eq!(get("hub.compute").len(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
