//! A process's hop histograms and counters, written to the run directory about once a second (so a
//! process that crashes leaves what it measured) and at exit, by a writer thread of its own.
//!
//! The compute thread never touches a file: once a second [`Telemetry::tick`] swaps the
//! histograms for an empty set (no allocation) and hands the finished interval and a
//! copy of the counters to the writer over a crossbeam channel; the writer compresses and appends
//! the interval log, writes the counters, empties the histograms and hands them back. When the
//! writer is still busy with the last interval (a slow disk), the next tick leaves the histograms
//! recording and tries again a second later: the interval grows, nothing is lost and nobody
//! waits. [`Telemetry::finish`] waits for the writer and writes the last interval itself.

use crate::hops::{HopHistograms, IntervalLog, NamedHistograms};
use crate::stats::ProcessStats;
use crossbeam_channel::{bounded, Receiver, Sender};
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

/// One second's worth for the writer.
struct Job {
    hops: NamedHistograms,
    start: SystemTime,
    end: SystemTime,
    stats: ProcessStats,
}

/// The writer thread and its two channels (jobs out, emptied histograms back).
struct Writer {
    jobs: Sender<Job>,
    back: Receiver<NamedHistograms>,
    thread: JoinHandle<()>,
}

pub struct Telemetry {
    pub hops: HopHistograms,
    pub stats: ProcessStats,
    /// The empty histograms to swap in at the next tick (`None` while the writer holds them).
    spare: Option<NamedHistograms>,
    /// Whether the writer holds a job (and so the other set of histograms).
    in_flight: bool,
    writer: Option<Writer>,
    last: Instant,
}

/// Writes jobs until the channel closes; the first error is logged once.
fn write_jobs(
    mut log: Option<IntervalLog>,
    stats_dir: Option<(PathBuf, String)>,
    jobs: Receiver<Job>,
    back: Sender<NamedHistograms>,
) {
    let mut warned = false;
    for mut job in jobs {
        let result = log
            .as_mut()
            .map_or(Ok(()), |l| l.write(&job.hops, job.start, job.end))
            .and_then(|()| match &stats_dir {
                Some((dir, stem)) => job.stats.write_as(dir, stem),
                None => Ok(()),
            });
        if let (Err(e), false) = (result, warned) {
            tracing::warn!("cannot write latency logs to the run directory: {e}");
            warned = true;
        }
        for (_, h) in &mut job.hops {
            h.reset();
        }
        if back.send(job.hops).is_err() {
            return;
        }
    }
}

impl Telemetry {
    pub fn new(run_dir: Option<&Path>, process: &str) -> std::io::Result<Self> {
        let mut hops = HopHistograms::create(run_dir, process)?;
        let stem = hops.instance_stem().unwrap_or_else(|| process.to_string());
        let log = hops.take_log();
        let stats_dir = run_dir.map(|d| (d.to_path_buf(), stem));
        // One job in flight at a time: the spare set of histograms goes back and forth.
        let (jobs, jobs_rx) = bounded::<Job>(1);
        let (back_tx, back) = bounded::<NamedHistograms>(1);
        let thread = std::thread::Builder::new()
            .name("telemetry".into())
            .spawn(move || write_jobs(log, stats_dir, jobs_rx, back_tx))?;
        Ok(Self {
            hops,
            stats: ProcessStats::new(process),
            spare: None,
            in_flight: false,
            writer: Some(Writer { jobs, back, thread }),
            last: Instant::now(),
        })
    }

    /// Hands the last second to the writer when the last hand-off is more than a second ago.
    /// Cheap to call every iteration; never blocks, never touches a file.
    pub fn tick(&mut self) {
        if self.last.elapsed() >= Duration::from_secs(1) {
            self.flush();
        }
    }

    /// Hands the current interval and counters to the writer, if it is idle (else keeps
    /// recording into the same interval until the next call).
    pub fn flush(&mut self) {
        self.last = Instant::now();
        let Some(w) = &self.writer else { return };
        if self.in_flight {
            match w.back.try_recv() {
                Ok(set) => {
                    self.spare = Some(set);
                    self.in_flight = false;
                }
                Err(_) => return, // the writer still holds the last interval
            }
        }
        let job = self.next_job();
        let Some(w) = &self.writer else { return };
        match w.jobs.try_send(job) {
            Ok(()) => self.in_flight = true,
            // Unreachable with one job in flight at a time: keep the set rather than lose it.
            Err(e) => self.spare = Some(e.into_inner().hops),
        }
    }

    /// Ends the current interval into a job, recording going on into the spare set (one that
    /// matches the histograms' hops: allocated at the first hand-off or after hops were added).
    fn next_job(&mut self) -> Job {
        let mut set = match self.spare.take() {
            Some(s) if self.hops.same_hops(&s) => s,
            _ => self.hops.empty_like(),
        };
        let (start, end) = self.hops.swap_interval(&mut set);
        Job {
            hops: set,
            start,
            end,
            stats: self.stats.clone(),
        }
    }

    /// Records the process's final error (if any), writes the last interval and stops the writer.
    pub fn finish(&mut self, error: Option<String>) {
        self.stats.last_error = error;
        self.stats.finished = true;
        let Some(w) = self.writer.take() else { return };
        if self.in_flight {
            self.spare = w.back.recv_timeout(Duration::from_secs(5)).ok();
            self.in_flight = false;
        }
        let job = self.next_job();
        let _ = w.jobs.send(job);
        drop(w.jobs);
        let _ = w.thread.join();
    }
}

impl Drop for Telemetry {
    fn drop(&mut self) {
        if let Some(w) = self.writer.take() {
            drop(w.jobs);
            let _ = w.thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every recorded value reaches the log, however the hand-offs fall (the writer busy or
    /// not), and the counters are written with `finished` set.
    #[test]
    fn the_writer_thread_loses_nothing_and_writes_the_counters_last() {
        let dir = std::env::temp_dir().join(format!("wam-tm-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut tm = Telemetry::new(Some(&dir), "p").unwrap();
        let a = tm.hops.hop("hub.compute");
        let mut total = 0;
        for round in 0..50u64 {
            for v in 0..(round % 7 + 1) {
                tm.hops.record(a, 1000 + v);
                total += 1;
            }
            tm.stats.received += 1;
            // Back-to-back hand-offs: most find the writer still busy with the last one.
            tm.flush();
            if round == 25 {
                // A hop registered later gets its own histograms in the next hand-off.
                let b = tm.hops.hop("hub.queue");
                tm.hops.record(b, 5);
            }
        }
        tm.finish(None);
        let bytes = std::fs::read(dir.join("hist/p.hlog")).unwrap();
        let merged = crate::hops::read_interval_log(&bytes).unwrap();
        let count = |n: &str| {
            merged
                .iter()
                .find(|(t, _)| t == n)
                .map_or(0, |(_, h)| h.len())
        };
        assert_eq!(count("hub.compute"), total);
        assert_eq!(count("hub.queue"), 1);
        let stats = ProcessStats::read(&dir.join("stats/p.json")).unwrap();
        assert!(stats.finished);
        assert_eq!(stats.received, 50);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
