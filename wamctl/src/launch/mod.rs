//! `wamctl run`: spawn, pin, wait for readiness, supervise, stop, merge, report.
//!
//! Supervision: every hub and head has a restart policy (`restart = "never" | "on-failure" |
//! "always"`, `max_restarts`, `restart_backoff_s`; docs/design.md §7 leaves the keys to us, see the
//! README). A process that exits without being asked to is restarted under its policy after its
//! backoff, and the restart is an event in the report, not a failure; without a policy (or past
//! `max_restarts`) it is a failure. A failed head never ends the run: the hub and the other heads
//! keep serving, and its stale iceoryx2 resources are removed at once so that no publisher waits
//! on it. A hub that fails for good, or a producer that fails, ends the run. `wamctl run` exits
//! non-zero when anything failed, naming every failed process and its last logged error.
//!
//! While a run goes, `wamctl head stop NAME` / `wamctl head start NAME` stop one head and start it
//! again (request files under `<run_dir>/control/`, answered by this supervisor).

mod child;
mod control;
mod external_hub;
mod pipeline;
mod resources;
mod supervisor;

pub use control::{head_control, head_swap};
pub use pipeline::run_pipeline;
pub(crate) use supervisor::Launcher;

use anyhow::{bail, Result};
use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};
use wam_runtime::{process, PipelineConfig};

#[derive(clap::Args)]
pub struct RunArgs {
    /// Pipeline TOML.
    #[arg(default_value = "configs/demo.toml")]
    pub config: PathBuf,
    /// Frames to publish (default: the config's [pipeline] frames or duration_s).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Where logs, histograms and the report go (default: runs/<timestamp>/).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// iceoryx2 service namespace (default: the config's [pipeline] namespace).
    #[arg(long)]
    pub ns: Option<String>,
    /// Record the run into DIR: frames, every head's outputs and, with `[pipeline]
    /// record_kv = true`, every KV cache (default: the config's `[pipeline] record`, relative
    /// to the run directory).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// `wamctl replay`: what is replayed instead of the producer's own frames.
    #[arg(skip)]
    pub replay: Option<crate::replay::Source>,
    /// A pipeline across hosts (`[pipeline.link]`): start this host's processes and its end of
    /// the link (run `wamctl run CONFIG --host NAME` once on every host).
    #[arg(long)]
    pub host: Option<String>,
}

/// How a run ended, for `wamctl replay` to compare.
pub struct RunOutcome {
    pub code: i32,
    /// Where this run's recording went, if it recorded.
    pub recording: Option<PathBuf>,
}

/// `runs/20261213-034501` (UTC).
fn timestamp_dir() -> PathBuf {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    PathBuf::from(format!(
        "runs/{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    ))
}

/// `--host` against `[pipeline.link]`: required with a link (and naming one of its hosts),
/// refused without one. Sets this process's iceoryx2 domain, which every process it starts
/// inherits.
fn check_host<'a>(
    cfg: &PipelineConfig,
    host: Option<&'a str>,
    replay: bool,
) -> Result<Option<&'a str>> {
    let Some(link) = &cfg.link else {
        if let Some(h) = host {
            bail!(
                "--host {h}: {} has no [pipeline.link] table (it runs on one host)",
                cfg.path.display()
            );
        }
        return Ok(None);
    };
    let hosts = link.hosts.keys().cloned().collect::<Vec<_>>().join(", ");
    let Some(h) = host else {
        bail!(
            "{} runs across hosts ({hosts}): pass --host NAME on each of them",
            cfg.path.display()
        );
    };
    let Some(entry) = link.hosts.get(h) else {
        bail!("--host {h}: not a host of {} ({hosts})", cfg.path.display());
    };
    if replay {
        bail!(
            "wamctl replay runs on one host; {} spans {hosts}",
            cfg.path.display()
        );
    }
    if let Some(d) = &entry.domain {
        // Single-threaded here: no thread reads the environment yet.
        std::env::set_var(process::DOMAIN_ENV, d);
    }
    Ok(Some(h))
}

pub fn run(args: RunArgs) -> Result<i32> {
    Ok(run_pipeline(args)?.code)
}
