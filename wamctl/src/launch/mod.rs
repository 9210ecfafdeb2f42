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
mod resources;
mod supervisor;

use crate::recorder::{RecordSpec, Recorder};
use child::{bin_dir, last_error, Program, Role, Spec};
use control::CONTROL_DIR;
pub use control::{head_control, head_swap};
pub(crate) use supervisor::Launcher;

use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use wam_runtime::config::{
    default_cores, dock_process_name, head_process_name, CoreRole, DockAt, Supervision,
};
use wam_runtime::report::{ResourceSample, RunMeta, RunReport};
use wam_runtime::{process, PipelineConfig, StopFlag};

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

pub fn run_pipeline(args: RunArgs) -> Result<RunOutcome> {
    let cfg = PipelineConfig::load(&args.config)?;
    let host = check_host(&cfg, args.host.as_deref(), args.replay.is_some())?;
    let here = |h: Option<&str>| host.is_none() || h == host;
    let replay = args.replay.as_ref();
    let kv_replay = replay.is_some_and(|r| r.kv);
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
    let records_here = here(cfg.producer_host());
    let recording = (records_here && (args.record.is_some() || cfg.pipeline.record.is_some()))
        || replay.is_some()
        || cfg.heads.iter().any(|h| h.shadow_of.is_some());
    if let Some(free) = crate::shm::free_bytes("/dev/shm") {
        crate::shm::check(&crate::shm::pools(&cfg, recording)?, free)
            .map_err(anyhow::Error::msg)?;
    }
    let ns = args.ns.unwrap_or_else(|| cfg.pipeline.namespace.clone());
    shm_types::ServiceNames::new(&ns)?;
    let frames = match replay {
        Some(r) => r.frames,
        None => args.frames.unwrap_or_else(|| cfg.frame_count()),
    };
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
        shadow_of: cfg
            .heads
            .iter()
            .filter_map(|h| h.shadow_of.clone().map(|of| (h.name.clone(), of)))
            .collect(),
        host: host.map(str::to_string),
        elsewhere: match host {
            Some(h) => crate::link::processes_by_host(&cfg)
                .into_iter()
                .filter(|(_, on)| on != h)
                .collect(),
            None => BTreeMap::new(),
        },
        ..RunMeta::default()
    };
    meta.write(&run_dir)?;
    let stop = StopFlag::install()?;
    process::cleanup_stale_nodes();
    // The channels that cross the link are opened first, with room for the link's ports.
    let _crossing = match host {
        Some(h) => {
            let node = process::create_node("wamctl-link-channels")?;
            let names = shm_types::ServiceNames::new(&ns)?;
            let channels = crate::link::CrossingChannels::open(&cfg, &node, &names, h, recording)?;
            Some((node, channels))
        }
        None => None,
    };
    // The recorder opens every channel next, with a reader slot of its own.
    let (record_arg, record_cfg) = if records_here {
        (&args.record, &cfg.pipeline.record)
    } else {
        (&None, &None)
    };
    let record = match (replay, record_arg, record_cfg) {
        (Some(_), _, _) => Some(RecordSpec {
            dir: run_dir.join("recording"),
            frames: false,
            kv: false,
        }),
        (None, Some(dir), _) => Some(RecordSpec {
            dir: dir.clone(),
            frames: true,
            kv: cfg.pipeline.record_kv,
        }),
        (None, None, Some(dir)) => Some(RecordSpec {
            dir: run_dir.join(dir),
            frames: true,
            kv: cfg.pipeline.record_kv,
        }),
        // Shadow heads answer nobody but the recorder: record the heads' outputs only.
        (None, None, None) if !meta.shadow_of.is_empty() => Some(RecordSpec {
            dir: run_dir.join("shadow"),
            frames: false,
            kv: false,
        }),
        (None, None, None) => None,
    };
    let recorder = match &record {
        Some(spec) => {
            println!("recording into {}", spec.dir.display());
            Some(Recorder::start(&cfg, &config_abs, &ns, spec)?)
        }
        None => None,
    };
    let pid_file = run_dir.join("wamctl.pid");
    std::fs::write(&pid_file, format!("{}\n", std::process::id()))?;

    let (exits_tx, exits) = crossbeam_channel::unbounded();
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
        exits_tx,
        exits,
        ticker: crossbeam_channel::tick(supervisor::TICK),
        exited: Vec::new(),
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
    // Replaying recorded caches: no hub computes, wamctl publishes them.
    if !kv_replay && here(cfg.hub_host()) {
        l.spawn(Spec {
            name: "hub".into(),
            role: Role::Hub,
            program: Program::Worker("hub-worker"),
            extra: Vec::new(),
            cores: hub_cores.clone(),
            supervision: cfg.hub.supervision,
            config: None,
        })?;
    }
    for (i, h) in cfg.heads.iter().enumerate() {
        if !here(cfg.head_host(h)) {
            continue;
        }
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
            config: None,
        })?;
    }

    // The dock processes of the heads that dock at the hub, beside it, on its cores.
    if !kv_replay && here(cfg.hub_host()) {
        for h in cfg.heads.iter().filter(|h| h.dock_at == DockAt::Hub) {
            l.spawn(Spec {
                name: dock_process_name(&h.name),
                role: Role::Head,
                program: Program::Worker("head-worker"),
                extra: vec!["--head".into(), h.name.clone(), "--dock".into()],
                cores: hub_cores.clone(),
                supervision: h.supervision,
                config: None,
            })?;
        }
    }
    if let (Some(h), Some(link)) = (host, &cfg.link) {
        l.spawn(Spec {
            name: crate::link::LINK_PROCESS.into(),
            role: Role::Link,
            program: Program::Link(h.to_string()),
            extra: Vec::new(),
            cores: Vec::new(),
            supervision: link.supervision,
            config: None,
        })?;
    }
    let producer_here = here(cfg.producer_host());

    // Phase 1: every hub and head has opened its ports (and, on the producer's host of a
    // pipeline across hosts, every host serves: its processes are ready and its link has
    // bridged every crossing service, this host's own link included, so that no first frame
    // finds a link without its ports).
    let hosts_serving: Vec<&str> = match host {
        Some(_) if producer_here => cfg.busy_hosts(),
        _ => Vec::new(),
    };
    let peers_dir = run_dir.join(crate::link::PEERS_DIR);
    let ready_deadline = Instant::now() + Duration::from_secs_f64(cfg.pipeline.ready_timeout_s);
    let mut fatal = false;
    loop {
        if l.poll() || stop.is_set() {
            fatal = true;
            break;
        }
        if l.all_ready() && hosts_serving.iter().all(|o| peers_dir.join(o).exists()) {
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
                .chain(
                    hosts_serving
                        .iter()
                        .filter(|o| !peers_dir.join(o).exists())
                        .map(|o| {
                            if Some(*o) == host {
                                format!("host {o}'s own link (its crossing services are not bridged yet: see logs/link.log)")
                            } else {
                                format!(
                                    "host {o} (not reachable over the link, or its processes not ready: run `wamctl run {} --host {o}` there)",
                                    args.config.display()
                                )
                            }
                        }),
                )
                .collect();
            l.failures.push(format!(
                "not ready within {} s: {}",
                cfg.pipeline.ready_timeout_s,
                waiting.join("; ")
            ));
            fatal = true;
            break;
        }
        l.wait();
    }

    // Phase 2: the producer runs its frames; heads (and a supervised hub) may fail and come back.
    if !fatal && kv_replay {
        if let (Some(r), Some(rec)) = (replay, &recorder) {
            let published = crate::replay::publish_kv(r, &cfg, &ns, &stop, &mut l)?;
            crate::replay::drain_outputs(rec, published, &cfg, &stop, &mut l);
        }
    } else if !fatal && !producer_here {
        // No producer here: serve until the producer's host has gone (the link then exits).
        println!(
            "host {}: serving until the producer's host {} ends the run (Ctrl-C stops here)",
            host.unwrap_or("?"),
            cfg.producer_host().unwrap_or("?")
        );
        loop {
            if l.poll() || stop.is_set() || l.finished(Role::Link) {
                break;
            }
            l.wait();
        }
    } else if !fatal {
        let producer_cores = cfg
            .producer
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&available, CoreRole::Producer));
        let mut extra = vec!["--frames".into(), frames.to_string()];
        if let Some(r) = replay {
            extra.extend(r.producer_args());
        }
        l.spawn(Spec {
            name: "producer".into(),
            role: Role::Producer,
            program: Program::Worker("producer"),
            extra,
            cores: producer_cores,
            supervision: Supervision::default(),
            config: None,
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
            l.wait();
        }
        l.resources.extend(latest.into_values());
    }
    l.stop_all(Duration::from_secs(5));
    let _ = std::fs::remove_file(&pid_file);
    if let (Some(rec), Some(spec)) = (recorder, &record) {
        match rec.finish() {
            Ok(streams) => {
                let parts: Vec<String> = streams
                    .iter()
                    .map(|(name, s)| format!("{name} {} ({} dropped)", s.records, s.dropped))
                    .collect();
                println!("recorded into {}: {}", spec.dir.display(), parts.join(", "));
                let dropped: u64 = streams.values().map(|s| s.dropped).sum();
                if dropped > 0 {
                    l.event(
                        "recorder",
                        "dropped",
                        format!("{dropped} samples not recorded: the disk was behind"),
                    );
                }
            }
            Err(e) => l
                .failures
                .push(format!("recording into {}: {e:#}", spec.dir.display())),
        }
        match crate::compare::shadows(&spec.dir, &meta.shadow_of, &run_dir) {
            Ok(shadows) => meta.shadows = shadows,
            Err(e) => l
                .failures
                .push(format!("comparing the shadow heads: {e:#}")),
        }
    }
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
    for f in &l.failures {
        eprintln!("error: {f}");
    }
    Ok(RunOutcome {
        code: i32::from(!l.failures.is_empty()),
        recording: record.map(|r| r.dir),
    })
}
