//! The smallest docked head: a binary of its own, outside head-worker's registry, that docks on a
//! running hub and publishes the mean of layer 0's V cache for every frame.
//!
//! ```sh
//! cargo build --release --example minimal_head
//! ./target/release/examples/minimal_head --config my-pipeline.toml --ns wam
//! ```
//!
//! `wamctl run` starts it from a head table with `command = ["target/release/examples/minimal_head"]`
//! (as `tests/tests/external_head.rs` does), appending `--config --ns --run-dir --head --cores`;
//! or start it by hand beside a hub and a producer of the same pipeline file and namespace. The
//! process around `forward` (the dock
//! check naming both shapes, transport, wake-ups, hop timing, drops, counters, SIGTERM) is
//! `head_worker::serve::run_head`, shared by every head; the producer records its outputs like
//! any head's when the pipeline file has a `[heads.mean]` table.

use clap::Parser;
use head_worker::head::{DockedHead, HeadError, HeadOutcome};
use shm_types::{KvCacheView, KvShape, OutputStatus};
use wam_runtime::{PipelineConfig, ServeArgs};

/// Publishes the mean of layer 0's V: one value per frame.
struct MeanOfFirstV {
    kv: KvShape,
}

impl DockedHead for MeanOfFirstV {
    fn kind(&self) -> &'static str {
        "mean"
    }

    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }

    fn output_shape(&self) -> &[u32] {
        &[1]
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        // A zero-copy view of the hub's cache in shared memory, f32 or bf16 as the pipeline's
        // `kv_dtype` says (`iter` widens bf16 values as it reads them).
        let v = kv.v(0);
        out[0] = (v.iter().map(f64::from).sum::<f64>() / v.len() as f64) as f32;
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: v.bytes() as u64,
        })
    }
}

/// The head's command line: the shared serve arguments (`--config`, `--ns`, `--run-dir`,
/// `--cores`) and its name in the pipeline.
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: ServeArgs,
    /// The head's name: `[heads.NAME]` in the pipeline file.
    #[arg(long, default_value = "mean")]
    head: String,
}

fn main() -> anyhow::Result<()> {
    wam_runtime::process::init_logging("head");
    let cli = Cli::parse();
    let cfg = PipelineConfig::load(&cli.args.config)?;
    let shape = cfg.hub_kv_shape()?;
    let worker = cli.args.start(&format!("head-{}", cli.head), |_| None)?;
    head_worker::serve::run_head(&cli.head, &mut MeanOfFirstV { kv: shape }, worker)?;
    Ok(())
}
