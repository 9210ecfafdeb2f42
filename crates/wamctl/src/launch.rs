//! `wamctl run`: spawn, pin, wait for readiness, run, stop, merge, report.
//!
//! Failure policy: a head that fails is recorded and the run goes on without it (the hub and the
//! other heads keep serving; its stale iceoryx2 resources are removed so that no publisher waits
//! on it); a hub or producer that fails ends the run. Either way `wamctl run` exits non-zero,
//! naming every failed process and its last logged error.

use anyhow::{bail, Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::fs::File;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use wam_runtime::config::{default_cores, head_process_name, CoreRole};
use wam_runtime::report::{RunMeta, RunReport};
use wam_runtime::{process, PipelineConfig, StopFlag};

pub struct RunArgs {
    pub config: PathBuf,
    pub frames: Option<u64>,
    pub run_dir: Option<PathBuf>,
    pub ns: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Hub,
    Head,
    Producer,
}

struct Proc {
    name: String,
    role: Role,
    binary: &'static str,
    child: Child,
    log: PathBuf,
    status: Option<ExitStatus>,
    /// Set once the process has been asked to stop (its exit is then expected).
    stopping: bool,
}

/// Where the worker binaries are: `WAM_BIN_DIR`, else beside this executable.
fn bin_dir() -> Result<PathBuf> {
    if let Some(d) = std::env::var_os("WAM_BIN_DIR") {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("cannot find the wamctl executable")?;
    Ok(exe.parent().map(Path::to_path_buf).unwrap_or_default())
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

/// The last error line of a log (ANSI colours stripped), or its last line.
fn last_error(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let clean: Vec<String> = text
        .lines()
        .map(strip_ansi)
        .filter(|l| !l.trim().is_empty())
        .collect();
    clean
        .iter()
        .rev()
        .find(|l| l.contains("ERROR"))
        .or_else(|| clean.last())
        .cloned()
        .unwrap_or_else(|| format!("nothing logged (see {})", log.display()))
}

fn strip_ansi(s: &str) -> String {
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

fn describe_exit(status: ExitStatus) -> String {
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
    fn failure(&self, status: ExitStatus) -> String {
        format!(
            "{} ({}, pid {}) {}: {}",
            self.name,
            self.binary,
            self.child.id(),
            describe_exit(status),
            last_error(&self.log)
        )
    }

    fn signal(&mut self, sig: Signal) {
        if self.status.is_none() {
            let _ = kill(Pid::from_raw(self.child.id() as i32), sig);
        }
    }
}

struct Launcher {
    procs: Vec<Proc>,
    failures: Vec<String>,
    bins: PathBuf,
    common: Vec<String>,
    run_dir: PathBuf,
}

impl Launcher {
    fn spawn(
        &mut self,
        name: &str,
        role: Role,
        binary: &'static str,
        extra: &[String],
        cores: &[usize],
    ) -> Result<()> {
        let log = self.run_dir.join("logs").join(format!("{name}.log"));
        let out = File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
        let err = out.try_clone()?;
        let exe = self.bins.join(binary);
        let cores: Vec<String> = cores.iter().map(|c| c.to_string()).collect();
        let child = Command::new(&exe)
            .arg("serve")
            .args(&self.common)
            .args(extra)
            .args(["--cores".to_string(), cores.join(",")])
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| {
                format!("cannot start {} (build the workspace first: cargo build --release; or set WAM_BIN_DIR)", exe.display())
            })?;
        tracing::info!(
            process = name,
            pid = child.id(),
            cores = cores.join(","),
            "started"
        );
        self.procs.push(Proc {
            name: name.to_string(),
            role,
            binary,
            child,
            log,
            status: None,
            stopping: false,
        });
        Ok(())
    }

    /// Reaps exited children; returns true when a hub or producer failed (the run must end).
    fn poll(&mut self) -> bool {
        let mut fatal = false;
        let mut head_died = false;
        for p in &mut self.procs {
            if p.status.is_some() {
                continue;
            }
            if let Ok(Some(status)) = p.child.try_wait() {
                p.status = Some(status);
                let expected = p.stopping || (p.role == Role::Producer && status.success());
                if !expected {
                    let msg = p.failure(status);
                    tracing::error!("{msg}");
                    self.failures.push(msg);
                    match p.role {
                        Role::Head => head_died = true,
                        Role::Hub | Role::Producer => fatal = true,
                    }
                }
            }
        }
        if head_died {
            // Its ports stay registered until someone removes them; in lossless mode the hub would
            // otherwise wait for it forever.
            process::cleanup_stale_nodes();
        }
        fatal
    }

    fn all_ready(&self) -> Result<bool, String> {
        for p in &self.procs {
            if !self.run_dir.join("ready").join(&p.name).exists() {
                return Ok(false);
            }
        }
        Ok(true)
    }

    fn alive(&self, role: Role) -> bool {
        self.procs
            .iter()
            .any(|p| p.role == role && p.status.is_none())
    }

    /// SIGTERM everyone still running, wait up to `grace`, then SIGKILL.
    fn stop_all(&mut self, grace: Duration) {
        for p in &mut self.procs {
            p.stopping = true;
            p.signal(Signal::SIGTERM);
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline && self.procs.iter().any(|p| p.status.is_none()) {
            self.poll();
            std::thread::sleep(Duration::from_millis(10));
        }
        for p in &mut self.procs {
            if p.status.is_none() {
                self.failures.push(format!(
                    "{} ({}) did not stop within {grace:?} of SIGTERM: killed",
                    p.name, p.binary
                ));
                p.signal(Signal::SIGKILL);
                p.status = p.child.wait().ok();
            } else if let Some(status) = p.status {
                // Stopped on request, but with an error of its own.
                if p.stopping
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
}

pub fn run(args: RunArgs) -> Result<i32> {
    let cfg = PipelineConfig::load(&args.config)?;
    let available = process::available_cores();
    cfg.check_cores(&available)?;
    for h in &cfg.heads {
        head_worker::head::build_head(h, cfg.head_expected_kv_shape(h)?)?;
    }
    let ns = args.ns.unwrap_or_else(|| cfg.pipeline.namespace.clone());
    shm_types::ServiceNames::new(&ns)?;
    let frames = args.frames.unwrap_or_else(|| cfg.frame_count());
    if frames == 0 {
        bail!("--frames 0: publish at least one frame");
    }
    let run_dir = args.run_dir.unwrap_or_else(timestamp_dir);
    for sub in ["logs", "hist", "stats", "ready"] {
        std::fs::create_dir_all(run_dir.join(sub))
            .with_context(|| format!("cannot create {}", run_dir.join(sub).display()))?;
    }
    for stale in ["ready", "hist", "stats"] {
        for e in std::fs::read_dir(run_dir.join(stale))?.flatten() {
            let _ = std::fs::remove_file(e.path());
        }
    }
    let config_abs = std::fs::canonicalize(&args.config)?;
    std::fs::copy(&config_abs, run_dir.join("config.toml"))?;
    let heads: Vec<String> = cfg.heads.iter().map(|h| h.name.clone()).collect();
    let mut meta = RunMeta {
        config: args.config.display().to_string(),
        namespace: ns.clone(),
        frames,
        rate_hz: cfg.pipeline.rate_hz,
        delivery: cfg.pipeline.delivery.name().into(),
        heads: heads.clone(),
        ..RunMeta::default()
    };
    meta.write(&run_dir)?;
    let stop = StopFlag::install()?;
    process::cleanup_stale_nodes();

    let mut l = Launcher {
        procs: Vec::new(),
        failures: Vec::new(),
        bins: bin_dir()?,
        common: vec![
            "--config".into(),
            config_abs.display().to_string(),
            "--ns".into(),
            ns.clone(),
            "--run-dir".into(),
            run_dir.display().to_string(),
        ],
        run_dir: run_dir.clone(),
    };
    println!(
        "running {} ({} frames at {} Hz, {} delivery, namespace {ns}) -> {}",
        args.config.display(),
        frames,
        cfg.pipeline.rate_hz,
        cfg.pipeline.delivery.name(),
        run_dir.display()
    );
    let hub_cores = cfg
        .hub
        .cores
        .clone()
        .unwrap_or_else(|| default_cores(&available, CoreRole::Hub));
    l.spawn("hub", Role::Hub, "hub-worker", &[], &hub_cores)?;
    for (i, h) in cfg.heads.iter().enumerate() {
        let cores = h
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&available, CoreRole::Head(i)));
        l.spawn(
            &head_process_name(&h.name),
            Role::Head,
            "head-worker",
            &["--head".into(), h.name.clone()],
            &cores,
        )?;
    }

    // Phase 1: every hub and head has opened its ports.
    let ready_deadline = Instant::now() + Duration::from_secs_f64(cfg.pipeline.ready_timeout_s);
    let mut fatal = false;
    loop {
        if l.poll() || stop.is_set() {
            fatal = true;
            break;
        }
        if l.all_ready().unwrap_or(false) {
            break;
        }
        if Instant::now() > ready_deadline {
            let waiting: Vec<String> = l
                .procs
                .iter()
                .filter(|p| p.status.is_none() && !run_dir.join("ready").join(&p.name).exists())
                .map(|p| format!("{} (last log line: {})", p.name, last_error(&p.log)))
                .collect();
            l.failures.push(format!(
                "not ready within {} s: {}",
                cfg.pipeline.ready_timeout_s,
                waiting.join("; ")
            ));
            fatal = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }

    // Phase 2: the producer runs its frames; heads may fail without ending the run.
    if !fatal {
        let producer_cores = cfg
            .producer
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&available, CoreRole::Producer));
        l.spawn(
            "producer",
            Role::Producer,
            "producer",
            &["--frames".into(), frames.to_string()],
            &producer_cores,
        )?;
        loop {
            if l.poll() || stop.is_set() {
                break;
            }
            if !l.alive(Role::Producer) {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    l.stop_all(Duration::from_secs(5));
    if stop.is_set() {
        l.failures
            .push("wamctl was interrupted (SIGINT/SIGTERM) before the run finished".into());
    }

    meta.failures = l.failures.clone();
    meta.write(&run_dir)?;
    let report = RunReport::build(&run_dir)?;
    report.write(&run_dir)?;
    print!("{}", report.table());
    println!(
        "report: {}  (plot: percentiles.svg, per hop: hgrm/)",
        run_dir.join("summary.json").display()
    );
    if l.failures.is_empty() {
        Ok(0)
    } else {
        for f in &l.failures {
            eprintln!("error: {f}");
        }
        Ok(1)
    }
}
