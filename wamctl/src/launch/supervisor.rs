//! The supervisor: starts every process, watches it, restarts it under its policy, stops them all.
//!
//! Each child is waited on by a reaper thread of its own, which reports the exit over a crossbeam
//! channel; the supervisor blocks in `select!` on those reports and its ticker (restart backoffs,
//! kill deadlines, control requests, resource samples), so an exit is handled the moment it
//! happens and nothing sleeps in a loop.

use super::child::{describe_exit, Proc, Program, Role, Spec};
use anyhow::{Context, Result};
use crossbeam_channel::{Receiver, Sender};
use nix::sys::signal::Signal;
use std::collections::BTreeMap;
use std::fs::File;
use std::os::unix::process::ExitStatusExt;
use std::path::PathBuf;
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use wam_runtime::config::Restart;
use wam_runtime::process;
use wam_runtime::report::{ResourceSample, SupervisionEvent};

/// A child's exit, from its reaper thread.
pub(super) struct Exit {
    idx: usize,
    generation: u64,
    status: ExitStatus,
}

/// How often the supervisor looks at its timers and control requests when nothing exits.
pub(super) const TICK: Duration = Duration::from_millis(10);

pub(crate) struct Launcher {
    pub(super) procs: Vec<Proc>,
    pub(super) failures: Vec<String>,
    pub(super) events: Vec<SupervisionEvent>,
    pub(super) resources: Vec<ResourceSample>,
    pub(super) bins: PathBuf,
    pub(super) common: Vec<String>,
    pub(super) run_dir: PathBuf,
    pub(super) t0: Instant,
    pub(super) exits_tx: Sender<Exit>,
    pub(super) exits: Receiver<Exit>,
    pub(super) ticker: Receiver<Instant>,
    /// Exits received by [`Launcher::wait`], handled by the next [`Launcher::poll`].
    pub(super) exited: Vec<Exit>,
    /// `[hub] external = true`: the external hub's channels, watched while the run goes, and
    /// since when (and under which event) it has been gone.
    pub(super) external_hub: Option<super::external_hub::ExternalHub>,
    pub(super) external_hub_down: Option<(Instant, usize)>,
}

impl Launcher {
    /// Starts `spec` as process `idx`'s start number `generation`; a reaper thread waits on it.
    pub(super) fn start_child(
        &self,
        spec: &Spec,
        fresh: bool,
        idx: usize,
        generation: u64,
    ) -> Result<(u32, PathBuf, u64)> {
        let log = self.run_dir.join("logs").join(format!("{}.log", spec.name));
        let out = if fresh {
            File::create(&log)
        } else {
            File::options().append(true).create(true).open(&log)
        }
        .with_context(|| format!("cannot open {}", log.display()))?;
        let offset = out.metadata().map(|m| m.len()).unwrap_or(0);
        let err = out.try_clone()?;
        let _ = std::fs::remove_file(self.run_dir.join("ready").join(&spec.name));
        let cores: Vec<String> = spec.cores.iter().map(|c| c.to_string()).collect();
        let mut common = self.common.clone();
        if let (Some(c), Some(i)) = (&spec.config, common.iter().position(|a| a == "--config")) {
            common[i + 1] = c.display().to_string();
        }
        let mut command = match &spec.program {
            Program::Worker(b) => {
                let mut c = Command::new(self.bins.join(b));
                c.arg("serve");
                c
            }
            Program::Command(argv) => {
                let mut c = Command::new(&argv[0]);
                c.args(&argv[1..]);
                c
            }
            Program::Link(host) => {
                let mut c = Command::new(self.bins.join("wamctl"));
                c.args(["link", "--host", host]);
                c
            }
        };
        let mut child = command
            .args(&common)
            .args(&spec.extra)
            .args(["--cores".to_string(), cores.join(",")])
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| {
                format!("cannot start {:?} (build the workspace first: cargo build --release; or set WAM_BIN_DIR)", command.get_program())
            })?;
        let pid = child.id();
        tracing::info!(process = spec.name, pid, cores = cores.join(","), "started");
        let tx = self.exits_tx.clone();
        std::thread::Builder::new()
            .name(format!("reap-{pid}"))
            .spawn(move || {
                // `wait` fails only for a child already reaped; report it as killed.
                let status = child
                    .wait()
                    .unwrap_or_else(|_| ExitStatus::from_raw(Signal::SIGKILL as i32));
                let _ = tx.send(Exit {
                    idx,
                    generation,
                    status,
                });
            })
            .context("cannot start a reaper thread")?;
        Ok((pid, log, offset))
    }

    pub(super) fn spawn(&mut self, spec: Spec) -> Result<()> {
        self.spawn_with(spec, true)
    }

    /// Starts `spec` as a new process; `fresh`: its log starts empty (else it is appended to).
    pub(super) fn spawn_with(&mut self, spec: Spec, fresh: bool) -> Result<()> {
        let idx = self.procs.len();
        let (pid, log, log_offset) = self.start_child(&spec, fresh, idx, 0)?;
        self.procs.push(Proc {
            spec,
            pid,
            generation: 0,
            log,
            log_offset,
            status: None,
            stopping: false,
            kill_at: None,
            held: false,
            restarts: 0,
            restart_at: None,
            down_since: None,
            swap_of: None,
            swapped_by: None,
        });
        Ok(())
    }

    /// With an external hub: an event when it stops reading the frames or publishing the KV
    /// (the heads wait for it, as on a hub restart), and its `back_after_s` once it is back.
    pub(super) fn watch_external_hub(&mut self) {
        let Some(hub) = self.external_hub.as_mut() else {
            return;
        };
        let ready = hub.ready();
        match (ready, self.external_hub_down) {
            (false, None) => {
                tracing::warn!("the external hub went away (nothing reads the frames or publishes the KV); the heads wait for it");
                let e = self.event(
                    "external hub",
                    "went_away",
                    "nothing reads the frames or publishes the KV".into(),
                );
                self.external_hub_down = Some((Instant::now(), e));
            }
            (true, Some((since, e))) => {
                let back = since.elapsed().as_secs_f64();
                tracing::info!(process = "external hub", "serving again after {back:.2} s");
                self.events[e].back_after_s = Some(back);
                self.external_hub_down = None;
            }
            _ => {}
        }
    }

    pub(crate) fn event(&mut self, process: &str, action: &str, reason: String) -> usize {
        self.events.push(SupervisionEvent {
            process: process.to_string(),
            at_s: self.t0.elapsed().as_secs_f64(),
            action: action.into(),
            reason,
            back_after_s: None,
        });
        self.events.len() - 1
    }

    /// Starts process `i` again from its spec (a restart, or a start on request).
    pub(super) fn respawn(&mut self, i: usize) -> Result<()> {
        let spec = self.procs[i].spec.clone();
        let generation = self.procs[i].generation + 1;
        let (pid, log, offset) = self.start_child(&spec, false, i, generation)?;
        let p = &mut self.procs[i];
        p.pid = pid;
        p.generation = generation;
        p.log = log;
        p.log_offset = offset;
        p.status = None;
        p.stopping = false;
        p.kill_at = None;
        p.held = false;
        p.restart_at = None;
        Ok(())
    }

    /// Reaps exited children, restarts those whose policy says so, answers control requests.
    /// Returns true when a hub or producer failed for good (the run must end).
    pub(crate) fn poll(&mut self) -> bool {
        let mut fatal = false;
        let mut died = false;
        let now = Instant::now();
        // The exits reported since the last poll, by process (an older start's report is moot).
        let mut exited: Vec<Option<ExitStatus>> = vec![None; self.procs.len()];
        self.exited.extend(self.exits.try_iter());
        for e in self.exited.drain(..) {
            if self
                .procs
                .get(e.idx)
                .is_some_and(|p| p.generation == e.generation)
            {
                exited[e.idx] = Some(e.status);
            }
        }
        for (i, exit) in exited.into_iter().enumerate() {
            let mut p = &mut self.procs[i];
            if !p.running() {
                continue;
            }
            if p.kill_at.is_some_and(|t| now >= t) {
                p.signal(Signal::SIGKILL);
            }
            let Some(status) = exit else {
                continue;
            };
            p.status = Some(status);
            died = true;
            if let Some(j) = p.swapped_by {
                // The old process of a swap hands over and exits by itself.
                let (name, old, new) = (p.spec.name.clone(), p.pid, self.procs[j].pid);
                let how = if status.success() {
                    format!("pid {old} handed over between two frames to pid {new} and exited")
                } else {
                    format!(
                        "pid {old} {} during the swap; pid {new} serves",
                        describe_exit(status)
                    )
                };
                tracing::info!(process = name, "{how}");
                self.event(&name, "swapped", how);
                continue;
            }
            if let Some(old) = p.swap_of.take() {
                let msg = p.failure(status);
                let name = p.spec.name.clone();
                let o = &mut self.procs[old];
                if o.running() && o.swapped_by.is_some() {
                    // The new process died before taking over: the old one serves on, supervised.
                    o.swapped_by = None;
                    o.stopping = false;
                    o.held = false;
                    tracing::error!("{msg}; the swap is abandoned");
                    self.event(&name, "swap_failed", msg.clone());
                    self.failures.push(msg);
                    continue;
                }
                p = &mut self.procs[i];
            }
            // The producer ends the run; a link exits by itself only once the run is over.
            let expected = p.stopping
                || (matches!(p.spec.role, Role::Producer | Role::Link) && status.success());
            if expected {
                continue;
            }
            let msg = p.failure(status);
            let sup = p.spec.supervision;
            let wants = p.spec.role != Role::Producer
                && match sup.restart {
                    Restart::Never => false,
                    Restart::OnFailure => !status.success(),
                    Restart::Always => true,
                };
            if wants && p.restarts < sup.max_restarts {
                p.restarts += 1;
                let backoff = sup.backoff(p.restarts);
                p.restart_at = Some(now + backoff);
                let (name, n) = (p.spec.name.clone(), p.restarts);
                tracing::warn!(
                    "{msg}; restarting in {:.2} s (restart {n} of at most {})",
                    backoff.as_secs_f64(),
                    sup.max_restarts
                );
                let e = self.event(&name, "restarted", msg);
                self.procs[i].down_since = Some((now, e));
            } else {
                let msg = if wants {
                    format!("{msg} (gave up after {} restarts)", p.restarts)
                } else {
                    msg
                };
                let (name, role) = (p.spec.name.clone(), p.spec.role);
                tracing::error!("{msg}");
                if wants {
                    self.event(&name, "gave_up", msg.clone());
                }
                self.failures.push(msg);
                if matches!(role, Role::Hub | Role::Producer) {
                    fatal = true;
                }
            }
        }
        if died {
            // Its ports stay registered until someone removes them: a lossless publisher would
            // wait for a dead reader forever, and a restarted process would meet its leftovers.
            process::cleanup_stale_nodes();
        }
        for i in 0..self.procs.len() {
            if self.procs[i].restart_at.is_some_and(|t| now >= t) {
                if let Err(e) = self.respawn(i) {
                    let msg = format!("{}: restart failed: {e:#}", self.procs[i].spec.name);
                    tracing::error!("{msg}");
                    self.procs[i].restart_at = None;
                    fatal |= matches!(self.procs[i].spec.role, Role::Hub | Role::Producer);
                    self.failures.push(msg);
                }
            }
            let p = &mut self.procs[i];
            if let Some((since, e)) = p.down_since {
                if p.running() && self.run_dir.join("ready").join(&p.spec.name).exists() {
                    let back = since.elapsed().as_secs_f64();
                    tracing::info!(process = p.spec.name, "serving again after {back:.2} s");
                    self.events[e].back_after_s = Some(back);
                    p.down_since = None;
                }
            }
        }
        self.poll_control();
        fatal
    }

    /// Blocks until a child exits or the ticker fires (at most [`TICK`]).
    pub(crate) fn wait(&mut self) {
        crossbeam_channel::select! {
            recv(self.exits) -> e => self.exited.extend(e.ok()),
            recv(self.ticker) -> _ => {}
        }
    }

    pub(super) fn all_ready(&self) -> bool {
        self.procs
            .iter()
            .filter(|p| !p.held)
            .all(|p| self.run_dir.join("ready").join(&p.spec.name).exists() && p.running())
    }

    /// Whether a process of `role` exited by itself with success (a link at the end of a run).
    pub(super) fn finished(&self, role: Role) -> bool {
        self.procs.iter().any(|p| {
            p.spec.role == role
                && !p.stopping
                && p.restart_at.is_none()
                && p.status.is_some_and(|s| s.success())
        })
    }

    pub(super) fn alive(&self, role: Role) -> bool {
        self.procs
            .iter()
            .any(|p| p.spec.role == role && p.running())
    }

    /// SIGTERM everyone still running, wait up to `grace`, then SIGKILL.
    pub(super) fn stop_all(&mut self, grace: Duration) {
        for p in &mut self.procs {
            p.stopping = true;
            p.restart_at = None;
            p.signal(Signal::SIGTERM);
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline && self.procs.iter().any(Proc::running) {
            self.poll();
            self.wait();
        }
        for i in 0..self.procs.len() {
            if self.procs[i].running() {
                let p = &mut self.procs[i];
                self.failures.push(format!(
                    "{} ({}) did not stop within {grace:?} of SIGTERM: killed",
                    p.spec.name, p.spec.program
                ));
                p.signal(Signal::SIGKILL);
                // Its reaper reports the exit; a process SIGKILL cannot end is reported killed.
                let generation = p.generation;
                let status = std::iter::from_fn(|| self.exits.recv_timeout(grace).ok())
                    .find(|e| e.idx == i && e.generation == generation)
                    .map_or(ExitStatus::from_raw(Signal::SIGKILL as i32), |e| e.status);
                self.procs[i].status = Some(status);
            } else if let Some(status) = self.procs[i].status {
                let p = &self.procs[i];
                // Stopped on request, but with an error of its own.
                if p.stopping
                    && !p.held
                    && !status.success()
                    && status.signal() != Some(Signal::SIGTERM as i32)
                {
                    let msg = p.failure(status);
                    if !self.failures.contains(&msg) {
                        self.failures.push(msg);
                    }
                }
            }
        }
        process::cleanup_stale_nodes();
    }

    pub(super) fn restarts(&self) -> BTreeMap<String, u64> {
        self.procs
            .iter()
            .filter(|p| p.spec.role != Role::Producer)
            .map(|p| (p.spec.name.clone(), u64::from(p.restarts)))
            .collect()
    }
}
