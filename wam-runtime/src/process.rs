//! Process plumbing shared by the workers: logging, iceoryx2 node creation and stale-resource
//! cleanup, core pinning, and the readiness marker `wamctl` waits for.

use iceoryx2::prelude::*;
use shm_types::qos::Ipc;
use std::path::Path;

/// Logs to stderr (`RUST_LOG` filters; default `info`), and quiets iceoryx2 to errors (it would
/// otherwise warn in every process that no iceoryx2 config file was loaded).
pub fn init_logging(process: &str) {
    iceoryx2::prelude::set_log_level(LogLevel::Error);
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .try_init();
    tracing::debug!(process, "logging started");
}

/// The environment variable that puts a process in an iceoryx2 domain of its own: its value is
/// the prefix (`global.prefix`) of every iceoryx2 file the process creates or looks for, so two
/// domains on one machine share nothing in /dev/shm (`[pipeline.link.hosts.NAME] domain`;
/// `wamctl run --host NAME` sets it for itself and every process it starts).
pub const DOMAIN_ENV: &str = "WAM_IOX2_DOMAIN";

/// The iceoryx2 configuration of this process: iceoryx2's own, in the domain of
/// [`DOMAIN_ENV`] when it is set.
pub fn iox2_config() -> &'static Config {
    static CONFIG: std::sync::OnceLock<Config> = std::sync::OnceLock::new();
    CONFIG.get_or_init(|| {
        let mut config = Config::global_config().clone();
        if let Ok(prefix) = std::env::var(DOMAIN_ENV) {
            match FileName::new(prefix.as_bytes()) {
                Ok(p) => config.global.prefix = p,
                Err(e) => tracing::error!(
                    "{DOMAIN_ENV}={prefix:?} is not an iceoryx2 prefix ({e:?}); using {:?}",
                    config.global.prefix
                ),
            }
        }
        config
    })
}

/// Removes the iceoryx2 resources of every dead node (a crashed process leaves its ports, shared
/// memory and connections behind). Returns how many dead nodes were cleaned.
pub fn cleanup_stale_nodes() -> usize {
    let mut cleaned = 0;
    let result = Node::<Ipc>::list(iox2_config(), |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    if let Err(e) = result {
        tracing::warn!("cannot list iceoryx2 nodes for stale-resource cleanup: {e:?}");
    }
    if cleaned > 0 {
        tracing::info!(cleaned, "removed stale iceoryx2 resources of dead nodes");
    }
    cleaned
}

/// Creating the iceoryx2 node failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot create iceoryx2 node {name:?}: {detail}; check that /dev/shm is writable")]
pub struct NodeError {
    pub name: String,
    pub detail: String,
}

/// Cleans stale resources, then creates this process's node. Signals are handled by
/// [`crate::StopFlag`], not by iceoryx2, so every loop stops the same way.
pub fn create_node(name: &str) -> Result<Node<Ipc>, NodeError> {
    cleanup_stale_nodes();
    let err = |detail: String| NodeError {
        name: name.to_string(),
        detail,
    };
    let node_name = NodeName::new(name).map_err(|e| err(format!("{e:?}")))?;
    NodeBuilder::new()
        .config(iox2_config())
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| err(format!("{e:?}")))
}

/// The cores the calling thread may run on (respects taskset and cgroups).
pub fn available_cores() -> Vec<usize> {
    core_affinity::get_core_ids()
        .map(|ids| ids.into_iter().map(|c| c.id).collect())
        .unwrap_or_else(|| vec![0])
}

/// Pins the calling process (its current thread; threads started later inherit the mask).
pub fn pin_to_cores(cores: &[usize]) -> Result<(), String> {
    if cores.is_empty() {
        return Ok(());
    }
    if let [one] = cores {
        return if core_affinity::set_for_current(core_affinity::CoreId { id: *one }) {
            Ok(())
        } else {
            Err(format!(
                "cannot pin to core {one}: it does not exist or is not allowed here"
            ))
        };
    }
    let mut set = nix::sched::CpuSet::new();
    for &c in cores {
        set.set(c)
            .map_err(|e| format!("core {c} is out of range: {e}"))?;
    }
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
        .map_err(|e| format!("cannot pin to cores {cores:?}: {e}"))
}

/// Tells `wamctl` this process has opened all its ports: writes `<run_dir>/ready/<process>`.
pub fn mark_ready(run_dir: &Path, process: &str) -> std::io::Result<()> {
    let dir = run_dir.join("ready");
    std::fs::create_dir_all(&dir)?;
    std::fs::write(dir.join(process), format!("{}\n", std::process::id()))
}

/// An error and its causes as one line, `outer: cause: root`, leaving out a cause whose text
/// the line already holds (an error that shows its source in its own message and also keeps
/// it as `source()`, so that it is said once).
pub fn error_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

#[cfg(test)]
mod error_line_tests {
    use super::error_line;

    #[derive(Debug, thiserror::Error)]
    #[error("outer: {0}")]
    struct Shows(#[source] Inner);

    #[derive(Debug, thiserror::Error)]
    #[error("outer")]
    struct Hides(#[source] Inner);

    #[derive(Debug, thiserror::Error)]
    #[error("the tensor is missing")]
    struct Inner;

    #[test]
    fn each_cause_is_said_once() {
        assert_eq!(error_line(&Shows(Inner)), "outer: the tensor is missing");
        assert_eq!(error_line(&Hides(Inner)), "outer: the tensor is missing");
    }
}
