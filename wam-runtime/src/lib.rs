//! What every process of a WAM pipeline shares: the pipeline configuration, the monotonic
//! clock, stop signals, core pinning, readiness, the per-hop latency histograms, per-process
//! counters, the wait loop (WaitSet or spin) and the report that `wamctl` builds from a run.

pub mod alloc_count;
pub mod clock;
pub mod config;
pub mod hops;
pub mod normalizer;
pub mod process;
pub mod recording;
pub mod report;
pub mod stats;
pub mod telemetry;
pub mod wait;
pub mod worker;

pub use clock::monotonic_ns;
pub use config::{ConfigError, PipelineConfig};
pub use hops::{HopHistograms, HopId};
pub use stats::{ProcessStats, SeqTracker};
pub use telemetry::Telemetry;
pub use wait::{serve_loop, Step, StopFlag, Wakeup};
pub use worker::{ServeArgs, Worker};
