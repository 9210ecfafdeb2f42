//! A process's hop recorder and counters, flushed to the run directory about once a second
//! (so a process that crashes leaves what it measured) and at exit.

use crate::recorder::HopRecorder;
use crate::stats::ProcessStats;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct Telemetry {
    pub recorder: HopRecorder,
    pub stats: ProcessStats,
    /// `<process>` or `<process>.<n>` for the n-th restart: the file stem of logs and counters.
    stem: String,
    run_dir: Option<PathBuf>,
    last: Instant,
    warned: bool,
}

impl Telemetry {
    pub fn new(run_dir: Option<&Path>, process: &str) -> std::io::Result<Self> {
        let recorder = HopRecorder::create(run_dir, process)?;
        let stem = recorder
            .instance_stem()
            .unwrap_or_else(|| process.to_string());
        Ok(Self {
            recorder,
            stem,
            stats: ProcessStats::new(process),
            run_dir: run_dir.map(Path::to_path_buf),
            last: Instant::now(),
            warned: false,
        })
    }

    /// Flushes when the last flush is more than a second ago. Cheap to call every iteration.
    pub fn tick(&mut self) {
        if self.last.elapsed() >= Duration::from_secs(1) {
            self.flush();
        }
    }

    pub fn flush(&mut self) {
        self.last = Instant::now();
        let result = self.recorder.flush().and_then(|()| match &self.run_dir {
            Some(dir) => self.stats.write_as(dir, &self.stem),
            None => Ok(()),
        });
        if let Err(e) = result {
            if !self.warned {
                tracing::warn!("cannot write latency logs to the run directory: {e}");
                self.warned = true;
            }
        }
    }

    /// Records the process's final error (if any) and flushes.
    pub fn finish(&mut self, error: Option<String>) {
        self.stats.last_error = error;
        self.stats.finished = true;
        self.flush();
    }
}
