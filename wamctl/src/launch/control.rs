//! `wamctl head stop|start NAME` while a run goes: request files under `<run_dir>/control/`,
//! answered by the supervisor.

use super::child::{Program, Role};
use super::supervisor::Launcher;
use anyhow::{bail, Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::Path;
use std::time::{Duration, Instant};
use wam_runtime::config::head_process_name;

/// Requests that `wamctl head stop|start` leave for the supervisor.
pub(super) const CONTROL_DIR: &str = "control";

impl Launcher {
    /// Answers `wamctl head stop|start|swap NAME`: a request file `<op>.<head>` gets a reply file
    /// `<op>.<head>.done` holding `ok: ...` or `error: ...`.
    pub(super) fn poll_control(&mut self) {
        let dir = self.run_dir.join(CONTROL_DIR);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        for e in entries.flatten() {
            let file = e.file_name().to_string_lossy().to_string();
            let Some((op, head)) = file.split_once('.') else {
                continue;
            };
            if head.contains('.') || !matches!(op, "stop" | "start" | "swap") {
                continue;
            }
            let body = std::fs::read_to_string(e.path()).unwrap_or_default();
            let reply = self.control(op, head, &body);
            let _ = std::fs::write(dir.join(format!("{file}.done")), &reply);
            let _ = std::fs::remove_file(e.path());
            tracing::info!("control request {op} {head}: {reply}");
        }
    }

    pub(super) fn control(&mut self, op: &str, head: &str, body: &str) -> String {
        let name = head_process_name(head);
        // The newest process of that name (a swapped head has two).
        let Some(i) = self.procs.iter().rposition(|p| p.spec.name == name) else {
            let known: Vec<&str> = self
                .procs
                .iter()
                .filter(|p| p.spec.role == Role::Head)
                .filter_map(|p| p.spec.name.strip_prefix("head-"))
                .collect();
            return format!("error: no head {head:?} in this run; its heads: {known:?}");
        };
        let grace = Duration::from_secs(5);
        match op {
            "swap" => self.swap(i, head, body),
            "stop" => {
                let p = &mut self.procs[i];
                if !p.running() {
                    return format!("error: head {head:?} is not running");
                }
                p.stopping = true;
                p.held = true;
                p.restart_at = None;
                p.kill_at = Some(Instant::now() + grace);
                p.signal(Signal::SIGTERM);
                self.event(&name, "stopped_on_request", "wamctl head stop".into());
                format!("ok: stopping head {head:?} (SIGTERM; SIGKILL after {grace:?})")
            }
            _ => {
                if self.procs[i].running() {
                    return format!("error: head {head:?} is already running");
                }
                if let Err(e) = self.respawn(i) {
                    return format!("error: cannot start head {head:?}: {e:#}");
                }
                let e = self.event(&name, "started_on_request", "wamctl head start".into());
                self.procs[i].down_since = Some((Instant::now(), e));
                format!("ok: started head {head:?} (pid {})", self.procs[i].pid)
            }
        }
    }
}

/// What `wamctl head swap` asks for: other weights, or another pipeline file for the head.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub(super) struct SwapRequest {
    weights: Option<std::path::PathBuf>,
    config: Option<std::path::PathBuf>,
}

impl Launcher {
    /// Starts a new process of head `i` with `--takeover`; the serving one hands over to it
    /// between two frames and exits (an expected exit, reported as a `swapped` event).
    fn swap(&mut self, i: usize, head: &str, body: &str) -> String {
        let req: SwapRequest = match serde_json::from_str(body) {
            Ok(r) => r,
            Err(e) => return format!("error: a swap request that does not parse: {e}"),
        };
        let old = &self.procs[i];
        if !old.running() || old.stopping {
            return format!("error: head {head:?} is not serving");
        }
        if old.swapped_by.is_some() {
            return format!("error: head {head:?} is already being swapped");
        }
        let mut spec = old.spec.clone();
        if let Some(w) = &req.weights {
            if matches!(spec.program, Program::Command(_)) {
                return format!(
                    "error: head {head:?} runs a command of its own: swap it with --config (its table), not --weights"
                );
            }
            spec.extra
                .extend(["--weights".into(), w.display().to_string()]);
        }
        spec.extra.push("--takeover".into());
        if req.config.is_some() {
            spec.config = req.config.clone();
        }
        let j = self.procs.len();
        if let Err(e) = self.spawn_with(spec, false) {
            return format!("error: cannot start a new process of head {head:?}: {e:#}");
        }
        let (old_pid, new_pid) = (self.procs[i].pid, self.procs[j].pid);
        let o = &mut self.procs[i];
        o.swapped_by = Some(j);
        o.stopping = true;
        o.held = true;
        o.restart_at = None;
        self.procs[j].swap_of = Some(i);
        let what = match (&req.weights, &req.config) {
            (Some(w), _) => format!("weights {}", w.display()),
            (None, Some(c)) => format!("config {}", c.display()),
            (None, None) => "the same config".into(),
        };
        let name = self.procs[i].spec.name.clone();
        self.event(
            &name,
            "swap_started",
            format!("wamctl head swap: pid {new_pid} ({what}) takes over from pid {old_pid}"),
        );
        format!("ok: started pid {new_pid} ({what}); it takes over from pid {old_pid} between two frames")
    }
}

/// `wamctl head stop|start NAME`: asks the supervisor of a running `wamctl run` and waits for
/// its answer (and, for `start`, for the head to have opened its ports).
pub fn head_control(op: &str, head: &str, run_dir: &Path) -> Result<i32> {
    head_request(op, head, run_dir, "")
}

/// `wamctl head swap NAME [--weights W] [--config C]`: paths made absolute (the supervisor runs
/// elsewhere), then asked like `stop` and `start`; returns once the old process has handed over.
pub fn head_swap(
    head: &str,
    weights: Option<&Path>,
    config: Option<&Path>,
    run_dir: &Path,
) -> Result<i32> {
    let abs = |p: Option<&Path>| -> Result<Option<std::path::PathBuf>> {
        p.map(|p| std::fs::canonicalize(p).with_context(|| format!("{}", p.display())))
            .transpose()
    };
    let req = SwapRequest {
        weights: abs(weights)?,
        config: abs(config)?,
    };
    head_request("swap", head, run_dir, &serde_json::to_string(&req)?)
}

fn head_request(op: &str, head: &str, run_dir: &Path, body: &str) -> Result<i32> {
    shm_types::services::check_head_name(head)?;
    let pid_file = run_dir.join("wamctl.pid");
    let pid: i32 = std::fs::read_to_string(&pid_file)
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .with_context(|| {
            format!(
                "no `wamctl run` is serving {} (no {}); pass the run's --run-dir",
                run_dir.display(),
                pid_file.display()
            )
        })?;
    if kill(Pid::from_raw(pid), None).is_err() {
        bail!(
            "the `wamctl run` of {} (pid {pid}) is not running any more",
            run_dir.display()
        );
    }
    let dir = run_dir.join(CONTROL_DIR);
    std::fs::create_dir_all(&dir)?;
    let request = dir.join(format!("{op}.{head}"));
    let done = dir.join(format!("{op}.{head}.done"));
    let _ = std::fs::remove_file(&done);
    // Written under another name and renamed: the supervisor never reads half a request.
    let partial = dir.join(format!(".{op}.{head}.partial"));
    std::fs::write(&partial, body)
        .with_context(|| format!("cannot write {}", partial.display()))?;
    std::fs::rename(&partial, &request)
        .with_context(|| format!("cannot write {}", request.display()))?;
    let deadline = Instant::now() + Duration::from_secs(10);
    let reply = loop {
        if let Ok(r) = std::fs::read_to_string(&done) {
            let _ = std::fs::remove_file(&done);
            break r;
        }
        if Instant::now() > deadline {
            let _ = std::fs::remove_file(&request);
            bail!("the supervisor (pid {pid}) did not answer within 10 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    println!("{reply}");
    if reply.starts_with("error") {
        return Ok(1);
    }
    let ready = run_dir.join("ready").join(head_process_name(head));
    let deadline = Instant::now() + Duration::from_secs(30);
    match op {
        "start" | "swap" => {
            while !ready.exists() {
                if Instant::now() > deadline {
                    bail!(
                        "head {head:?} started but did not open its ports within 30 s; see {}",
                        run_dir
                            .join("logs")
                            .join(format!("head-{head}.log"))
                            .display()
                    );
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if op == "swap" {
                println!(
                    "head {head:?}: the new process is up; it takes over between two frames (the report's `swapped` event)"
                );
            } else {
                println!("head {head:?} is docked and serving");
            }
        }
        _ => println!("head {head:?} stopped; `wamctl head start {head}` starts it again"),
    }
    Ok(0)
}
