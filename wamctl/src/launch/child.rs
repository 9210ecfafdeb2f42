//! One supervised child process: what it runs, how it was started, how it ended.

use anyhow::{Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::ExitStatus;
use std::time::Instant;
use wam_runtime::config::Supervision;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Role {
    Hub,
    Head,
    Producer,
    /// This host's end of a pipeline across hosts (`wamctl link`).
    Link,
    /// `[text_encoder]`: encodes the hub's new prompts; off the frames' path, so its failure
    /// ends nothing (frames go on with the prompts the hub has).
    TextEncoder,
}

/// What a process runs.
#[derive(Debug, Clone)]
pub(super) enum Program {
    /// One of the workspace's binaries, as `<binary> serve`.
    Worker(&'static str),
    /// A head of its own (`[heads.NAME] command`): the program and its arguments.
    Command(Vec<String>),
    /// `wamctl link --host NAME`.
    Link(String),
}

impl std::fmt::Display for Program {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Program::Worker(b) => f.write_str(b),
            Program::Command(argv) => f.write_str(&argv[0]),
            Program::Link(_) => f.write_str("wamctl link"),
        }
    }
}

/// How to start one process (again).
#[derive(Debug, Clone)]
pub(super) struct Spec {
    pub(super) name: String,
    pub(super) role: Role,
    pub(super) program: Program,
    pub(super) extra: Vec<String>,
    pub(super) cores: Vec<usize>,
    pub(super) supervision: Supervision,
    /// Another pipeline file than the run's (`wamctl head swap --config`).
    pub(super) config: Option<PathBuf>,
}

pub(super) struct Proc {
    pub(super) spec: Spec,
    /// The current start's pid; its `Child` is owned by the reaper thread that waits on it.
    pub(super) pid: u32,
    /// Starts so far: an exit report names the start it is of.
    pub(super) generation: u64,
    pub(super) log: PathBuf,
    /// Where this start's lines begin in the log (a restart appends to it).
    pub(super) log_offset: u64,
    pub(super) status: Option<ExitStatus>,
    /// Set once wamctl asked the process to stop (its exit is then expected).
    pub(super) stopping: bool,
    /// SIGKILL after this, when a requested stop takes too long.
    pub(super) kill_at: Option<Instant>,
    /// Stopped by `wamctl head stop`: stays down until `wamctl head start`.
    pub(super) held: bool,
    pub(super) restarts: u32,
    pub(super) restart_at: Option<Instant>,
    /// Since when it has been down; cleared (and the event completed) once it is ready again.
    pub(super) down_since: Option<(Instant, usize)>,
    /// `wamctl head swap`: for the new process, the index of the one it takes over from; for
    /// that one, the index of its successor.
    pub(super) swap_of: Option<usize>,
    pub(super) swapped_by: Option<usize>,
}

/// Where the worker binaries are: `WAM_BIN_DIR`, else beside this executable.
pub(super) fn bin_dir() -> Result<PathBuf> {
    if let Some(d) = std::env::var_os("WAM_BIN_DIR") {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("cannot find the wamctl executable")?;
    Ok(exe.parent().map(Path::to_path_buf).unwrap_or_default())
}

/// The last error line of a log from byte `offset` on (ANSI colours stripped), or its last line.
pub(super) fn last_error(log: &Path, offset: u64) -> String {
    let bytes = std::fs::read(log).unwrap_or_default();
    let text = String::from_utf8_lossy(bytes.get(offset as usize..).unwrap_or_default());
    let clean: Vec<String> = text
        .lines()
        .map(strip_ansi)
        .filter(|l| !l.trim().is_empty())
        .collect();
    match clean.iter().rev().find(|l| l.contains("ERROR")) {
        Some(error) => error.clone(),
        None => match clean.last() {
            // Not an error, only context: kept to one readable line (the log has the rest).
            Some(last) => {
                let cut = last.char_indices().nth(200).map_or(last.len(), |(i, _)| i);
                let more = if cut < last.len() { "..." } else { "" };
                format!("no error logged; last line: {}{more}", &last[..cut])
            }
            None => format!("nothing logged (see {})", log.display()),
        },
    }
}

pub(super) fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

pub(super) fn describe_exit(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with status {c}"),
        (None, Some(s)) => {
            let name = Signal::try_from(s)
                .map(|s| s.as_str().to_string())
                .unwrap_or_else(|_| format!("signal {s}"));
            format!("was killed by {name}")
        }
        _ => "ended".into(),
    }
}

impl Proc {
    pub(super) fn failure(&self, status: ExitStatus) -> String {
        format!(
            "{} ({}, pid {}) {}: {}",
            self.spec.name,
            self.spec.program,
            self.pid,
            describe_exit(status),
            last_error(&self.log, self.log_offset)
        )
    }

    pub(super) fn signal(&mut self, sig: Signal) {
        if self.status.is_none() {
            let _ = kill(Pid::from_raw(self.pid as i32), sig);
        }
    }

    pub(super) fn running(&self) -> bool {
        self.status.is_none()
    }
}
