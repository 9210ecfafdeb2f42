//! `wamctl run`: spawn, pin, wait for readiness, supervise, stop, merge, report.
//!
//! Supervision: every hub and head has a restart policy (`restart = "never" | "on-failure" |
//! "always"`, `max_restarts`, `restart_backoff_s`; DESIGN §7 leaves the keys to us, see the
//! README). A process that exits without being asked to is restarted under its policy after its
//! backoff, and the restart is an event in the report, not a failure; without a policy (or past
//! `max_restarts`) it is a failure. A failed head never ends the run: the hub and the other heads
//! keep serving, and its stale iceoryx2 resources are removed at once so that no publisher waits
//! on it. A hub that fails for good, or a producer that fails, ends the run. `wamctl run` exits
//! non-zero when anything failed, naming every failed process and its last logged error.
//!
//! While a run goes, `wamctl head stop NAME` / `wamctl head start NAME` stop one head and start it
//! again (request files under `<run_dir>/control/`, answered by this supervisor).

use anyhow::{bail, Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::collections::BTreeMap;
use std::fs::File;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use wam_runtime::config::{default_cores, head_process_name, CoreRole, Restart, Supervision};
use wam_runtime::report::{ResourceSample, RunMeta, RunReport, SupervisionEvent};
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

/// What a process runs.
#[derive(Debug, Clone)]
enum Program {
    /// One of the workspace's binaries, as `<binary> serve`.
    Worker(&'static str),
    /// A head of its own (`[heads.NAME] command`): the program and its arguments.
    Command(Vec<String>),
}

impl std::fmt::Display for Program {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Program::Worker(b) => f.write_str(b),
            Program::Command(argv) => f.write_str(&argv[0]),
        }
    }
}

/// How to start one process (again).
#[derive(Debug, Clone)]
struct Spec {
    name: String,
    role: Role,
    program: Program,
    extra: Vec<String>,
    cores: Vec<usize>,
    supervision: Supervision,
}

struct Proc {
    spec: Spec,
    child: Child,
    log: PathBuf,
    /// Where this start's lines begin in the log (a restart appends to it).
    log_offset: u64,
    status: Option<ExitStatus>,
    /// Set once wamctl asked the process to stop (its exit is then expected).
    stopping: bool,
    /// SIGKILL after this, when a requested stop takes too long.
    kill_at: Option<Instant>,
    /// Stopped by `wamctl head stop`: stays down until `wamctl head start`.
    held: bool,
    restarts: u32,
    restart_at: Option<Instant>,
    /// Since when it has been down; cleared (and the event completed) once it is ready again.
    down_since: Option<(Instant, usize)>,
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

/// The last error line of a log from byte `offset` on (ANSI colours stripped), or its last line.
fn last_error(log: &Path, offset: u64) -> String {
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
            self.spec.name,
            self.spec.program,
            self.child.id(),
            describe_exit(status),
            last_error(&self.log, self.log_offset)
        )
    }

    fn signal(&mut self, sig: Signal) {
        if self.status.is_none() {
            let _ = kill(Pid::from_raw(self.child.id() as i32), sig);
        }
    }

    fn running(&self) -> bool {
        self.status.is_none()
    }
}

struct Launcher {
    procs: Vec<Proc>,
    failures: Vec<String>,
    events: Vec<SupervisionEvent>,
    resources: Vec<ResourceSample>,
    bins: PathBuf,
    common: Vec<String>,
    run_dir: PathBuf,
    t0: Instant,
}

/// Requests that `wamctl head stop|start` leave for the supervisor.
const CONTROL_DIR: &str = "control";

impl Launcher {
    fn start_child(&self, spec: &Spec, fresh: bool) -> Result<(Child, PathBuf, u64)> {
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
        };
        let child = command
            .args(&self.common)
            .args(&spec.extra)
            .args(["--cores".to_string(), cores.join(",")])
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| {
                format!("cannot start {:?} (build the workspace first: cargo build --release; or set WAM_BIN_DIR)", command.get_program())
            })?;
        tracing::info!(
            process = spec.name,
            pid = child.id(),
            cores = cores.join(","),
            "started"
        );
        Ok((child, log, offset))
    }

    fn spawn(&mut self, spec: Spec) -> Result<()> {
        let (child, log, log_offset) = self.start_child(&spec, true)?;
        self.procs.push(Proc {
            spec,
            child,
            log,
            log_offset,
            status: None,
            stopping: false,
            kill_at: None,
            held: false,
            restarts: 0,
            restart_at: None,
            down_since: None,
        });
        Ok(())
    }

    fn event(&mut self, process: &str, action: &str, reason: String) -> usize {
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
    fn respawn(&mut self, i: usize) -> Result<()> {
        let spec = self.procs[i].spec.clone();
        let (child, log, offset) = self.start_child(&spec, false)?;
        let p = &mut self.procs[i];
        p.child = child;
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
    fn poll(&mut self) -> bool {
        let mut fatal = false;
        let mut died = false;
        let now = Instant::now();
        for i in 0..self.procs.len() {
            let p = &mut self.procs[i];
            if !p.running() {
                continue;
            }
            if p.kill_at.is_some_and(|t| now >= t) {
                p.signal(Signal::SIGKILL);
            }
            let Ok(Some(status)) = p.child.try_wait() else {
                continue;
            };
            p.status = Some(status);
            died = true;
            let expected = p.stopping || (p.spec.role == Role::Producer && status.success());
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
                if role != Role::Head {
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
                    fatal |= self.procs[i].spec.role != Role::Head;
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

    /// Answers `wamctl head stop|start NAME`: a request file `<op>.<head>` gets a reply file
    /// `<op>.<head>.done` holding `ok: ...` or `error: ...`.
    fn poll_control(&mut self) {
        let dir = self.run_dir.join(CONTROL_DIR);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        for e in entries.flatten() {
            let file = e.file_name().to_string_lossy().to_string();
            let Some((op, head)) = file.split_once('.') else {
                continue;
            };
            if head.contains('.') || !matches!(op, "stop" | "start") {
                continue;
            }
            let reply = self.control(op, head);
            let _ = std::fs::write(dir.join(format!("{file}.done")), &reply);
            let _ = std::fs::remove_file(e.path());
            tracing::info!("control request {op} {head}: {reply}");
        }
    }

    fn control(&mut self, op: &str, head: &str) -> String {
        let name = head_process_name(head);
        let Some(i) = self.procs.iter().position(|p| p.spec.name == name) else {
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
                format!(
                    "ok: started head {head:?} (pid {})",
                    self.procs[i].child.id()
                )
            }
        }
    }

    fn all_ready(&self) -> bool {
        self.procs
            .iter()
            .filter(|p| !p.held)
            .all(|p| self.run_dir.join("ready").join(&p.spec.name).exists() && p.running())
    }

    fn alive(&self, role: Role) -> bool {
        self.procs
            .iter()
            .any(|p| p.spec.role == role && p.running())
    }

    /// Resource use of every running process (Linux /proc), tagged `when`.
    fn sample_resources(&self, when: &str) -> Vec<ResourceSample> {
        let (shm, shm_resident) = dev_shm_bytes();
        let mut out = Vec::new();
        for p in &self.procs {
            if !p.running() {
                continue;
            }
            let pid = p.child.id();
            let Some((rss_kib, rss_anon_kib)) = rss_kib(pid) else {
                continue;
            };
            out.push(ResourceSample {
                process: p.spec.name.clone(),
                pid,
                when: when.into(),
                rss_kib,
                rss_anon_kib,
                open_fds: std::fs::read_dir(format!("/proc/{pid}/fd"))
                    .map(|d| d.count() as u64)
                    .unwrap_or(0),
                dev_shm_bytes: shm,
                dev_shm_resident_bytes: shm_resident,
            });
        }
        out
    }

    /// SIGTERM everyone still running, wait up to `grace`, then SIGKILL.
    fn stop_all(&mut self, grace: Duration) {
        for p in &mut self.procs {
            p.stopping = true;
            p.restart_at = None;
            p.signal(Signal::SIGTERM);
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline && self.procs.iter().any(Proc::running) {
            self.poll();
            std::thread::sleep(Duration::from_millis(10));
        }
        for p in &mut self.procs {
            if p.running() {
                self.failures.push(format!(
                    "{} ({}) did not stop within {grace:?} of SIGTERM: killed",
                    p.spec.name, p.spec.program
                ));
                p.signal(Signal::SIGKILL);
                p.status = p.child.wait().ok();
            } else if let Some(status) = p.status {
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

    fn restarts(&self) -> BTreeMap<String, u64> {
        self.procs
            .iter()
            .filter(|p| p.spec.role != Role::Producer)
            .map(|p| (p.spec.name.clone(), u64::from(p.restarts)))
            .collect()
    }
}

/// `VmRSS` and `RssAnon` of a process, in KiB.
fn rss_kib(pid: u32) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |key: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some((field("VmRSS:")?, field("RssAnon:").unwrap_or(0)))
}

/// Bytes of the files under /dev/shm: apparent (their lengths) and resident (their allocated
/// blocks).
fn dev_shm_bytes() -> (u64, u64) {
    use std::os::unix::fs::MetadataExt;
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .filter_map(|e| e.metadata().ok())
                .fold((0, 0), |(a, r), m| (a + m.len(), r + m.blocks() * 512))
        })
        .unwrap_or((0, 0))
}

pub fn run(args: RunArgs) -> Result<i32> {
    let cfg = PipelineConfig::load(&args.config)?;
    let available = process::available_cores();
    cfg.check_cores(&available)?;
    // Every head table checked (keys, values, expected shape) before anything starts; no head
    // is built and no weights are loaded here.
    for h in &cfg.heads {
        // A head of its own (`command`) checks its own table when it starts.
        if h.command.is_none() {
            head_worker::registry::check_head(h, cfg.head_expected_kv_shape(h)?)?;
        }
    }
    // The shared-memory pools fit in /dev/shm, or nothing starts.
    if let Some(free) = crate::shm::free_bytes("/dev/shm") {
        crate::shm::check(&crate::shm::pools(&cfg)?, free).map_err(anyhow::Error::msg)?;
    }
    let ns = args.ns.unwrap_or_else(|| cfg.pipeline.namespace.clone());
    shm_types::ServiceNames::new(&ns)?;
    let frames = args.frames.unwrap_or_else(|| cfg.frame_count());
    if frames == 0 {
        bail!("--frames 0: publish at least one frame");
    }
    let default_dir = args.run_dir.is_none();
    let run_dir = args.run_dir.unwrap_or_else(timestamp_dir);
    for sub in ["logs", "hist", "stats", "ready", CONTROL_DIR] {
        std::fs::create_dir_all(run_dir.join(sub))
            .with_context(|| format!("cannot create {}", run_dir.join(sub).display()))?;
    }
    for stale in ["ready", "hist", "stats", CONTROL_DIR] {
        for e in std::fs::read_dir(run_dir.join(stale))?.flatten() {
            let _ = std::fs::remove_file(e.path());
        }
    }
    if default_dir {
        // `runs/latest` -> this run, for `wamctl head` and `wamctl report` without --run-dir.
        if let Some(name) = run_dir.file_name() {
            let link = run_dir.with_file_name("latest");
            let _ = std::fs::remove_file(&link);
            let _ = std::os::unix::fs::symlink(name, &link);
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
    let pid_file = run_dir.join("wamctl.pid");
    std::fs::write(&pid_file, format!("{}\n", std::process::id()))?;

    let mut l = Launcher {
        procs: Vec::new(),
        failures: Vec::new(),
        events: Vec::new(),
        resources: Vec::new(),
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
        t0: Instant::now(),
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
    l.spawn(Spec {
        name: "hub".into(),
        role: Role::Hub,
        program: Program::Worker("hub-worker"),
        extra: Vec::new(),
        cores: hub_cores,
        supervision: cfg.hub.supervision,
    })?;
    for (i, h) in cfg.heads.iter().enumerate() {
        let cores = h
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&available, CoreRole::Head(i)));
        l.spawn(Spec {
            name: head_process_name(&h.name),
            role: Role::Head,
            program: h
                .command
                .clone()
                .map_or(Program::Worker("head-worker"), Program::Command),
            extra: vec!["--head".into(), h.name.clone()],
            cores,
            supervision: h.supervision,
        })?;
    }

    // Phase 1: every hub and head has opened its ports.
    let ready_deadline = Instant::now() + Duration::from_secs_f64(cfg.pipeline.ready_timeout_s);
    let mut fatal = false;
    loop {
        if l.poll() || stop.is_set() {
            fatal = true;
            break;
        }
        if l.all_ready() {
            break;
        }
        if Instant::now() > ready_deadline {
            let waiting: Vec<String> = l
                .procs
                .iter()
                .filter(|p| !run_dir.join("ready").join(&p.spec.name).exists())
                .map(|p| {
                    format!(
                        "{} (last log line: {})",
                        p.spec.name,
                        last_error(&p.log, p.log_offset)
                    )
                })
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

    // Phase 2: the producer runs its frames; heads (and a supervised hub) may fail and come back.
    if !fatal {
        let producer_cores = cfg
            .producer
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&available, CoreRole::Producer));
        l.spawn(Spec {
            name: "producer".into(),
            role: Role::Producer,
            program: Program::Worker("producer"),
            extra: vec!["--frames".into(), frames.to_string()],
            cores: producer_cores,
            supervision: Supervision::default(),
        })?;
        if cfg.producer.external {
            println!(
                "[producer] external = true: waiting for an external producer (e.g. the Python client: WamClient({ns:?})) to publish {frames} frames; Ctrl-C ends the run"
            );
        }
        // Resources are sampled once warm (warm-up frames done, plus a tenth of the run) and at
        // the end: growth between the two is a leak.
        let rate = cfg.pipeline.rate_hz;
        let warm_after = Duration::from_secs_f64(
            (cfg.pipeline.warmup_frames as f64 / rate + 0.1 * frames as f64 / rate).max(0.5),
        );
        // The `end` figures are the last ones sampled (each second) while the process ran.
        let producer_start = Instant::now();
        let mut warm_sampled = false;
        let mut last_sample = Instant::now();
        let mut latest: BTreeMap<u32, ResourceSample> = BTreeMap::new();
        loop {
            if l.poll() || stop.is_set() {
                break;
            }
            if !l.alive(Role::Producer) {
                break;
            }
            if !warm_sampled && producer_start.elapsed() >= warm_after {
                let warm = l.sample_resources("warm");
                l.resources.extend(warm);
                warm_sampled = true;
            }
            if warm_sampled && last_sample.elapsed() >= Duration::from_secs(1) {
                for r in l.sample_resources("end") {
                    latest.insert(r.pid, r);
                }
                last_sample = Instant::now();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        l.resources.extend(latest.into_values());
    }
    l.stop_all(Duration::from_secs(5));
    let _ = std::fs::remove_file(&pid_file);
    if stop.is_set() {
        l.failures
            .push("wamctl was interrupted (SIGINT/SIGTERM) before the run finished".into());
    }

    meta.failures = l.failures.clone();
    meta.restarts = l.restarts();
    meta.events = l.events.clone();
    meta.resources = l.resources.clone();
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

/// `wamctl head stop|start NAME`: asks the supervisor of a running `wamctl run` and waits for
/// its answer (and, for `start`, for the head to have opened its ports).
pub fn head_control(op: &str, head: &str, run_dir: &Path) -> Result<i32> {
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
    std::fs::write(&request, b"").with_context(|| format!("cannot write {}", request.display()))?;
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
        "start" => {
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
            println!("head {head:?} is docked and serving");
        }
        _ => println!("head {head:?} stopped; `wamctl head start {head}` starts it again"),
    }
    Ok(0)
}
