//! `wamctl run` phase by phase: the checks before anything starts ([`RunPlan`]), the run
//! directory and its summary, the recorder, the workers spawned, the wait until every one is
//! ready (phase 1), the frames (phase 2: the producer, a KV replay, or serving for another
//! host's producer), then the stop, the recording's end and the report.

use super::child::{bin_dir, last_error, Program, Role, Spec};
use super::control::CONTROL_DIR;
use super::supervisor::{self, Launcher};
use super::{check_host, timestamp_dir, RunArgs, RunOutcome};
use crate::recorder::{RecordSpec, Recorder};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use wam_runtime::config::{
    default_cores, dock_process_name, head_process_name, CoreRole, DockAt, Supervision,
};
use wam_runtime::report::{ResourceSample, RunMeta, RunReport};
use wam_runtime::{process, PipelineConfig, StopFlag};

/// Runs a pipeline file to its end: every process spawned, pinned, supervised and stopped, their
/// histograms merged into the report.
pub fn run_pipeline(args: RunArgs) -> Result<RunOutcome> {
    let plan = RunPlan::check(&args)?;
    let (run_dir, config_abs) = prepare_run_dir(args.run_dir.clone(), &args.config)?;
    let mut meta = plan.meta();
    meta.write(&run_dir)?;
    let stop = StopFlag::install()?;
    process::cleanup_stale_nodes();
    // The channels that cross the link are opened first, with room for the link's ports.
    let _crossing = match plan.host {
        Some(h) => {
            let node = process::create_node("wamctl-link-channels")?;
            let names = shm_types::ServiceNames::new(&plan.ns)?;
            let channels =
                crate::link::CrossingChannels::open(&plan.cfg, &node, &names, h, plan.recording)?;
            Some((node, channels))
        }
        None => None,
    };
    // The recorder opens every channel next, with a reader slot of its own.
    let record = plan.record_spec(&run_dir, !meta.shadow_of.is_empty());
    let recorder = match &record {
        Some(spec) => {
            println!("recording into {}", spec.dir.display());
            Some(Recorder::start(&plan.cfg, &config_abs, &plan.ns, spec)?)
        }
        None => None,
    };
    let pid_file = run_dir.join("wamctl.pid");
    std::fs::write(&pid_file, format!("{}\n", std::process::id()))?;
    let mut l = plan.launcher(&config_abs, &run_dir)?;
    plan.spawn_workers(&mut l)?;
    if plan.wait_ready(&mut l, &run_dir, &stop) {
        plan.run_frames(&mut l, recorder.as_ref(), &stop)?;
    }
    l.stop_all(Duration::from_secs(5));
    let _ = std::fs::remove_file(&pid_file);
    if let (Some(rec), Some(spec)) = (recorder, &record) {
        finish_recording(&mut l, rec, spec, &mut meta, &run_dir);
    }
    if stop.is_set() {
        l.failures
            .push("wamctl was interrupted (SIGINT/SIGTERM) before the run finished".into());
    }
    report(l, meta, &run_dir, record)
}

/// A run as its pipeline file and arguments make it, checked before anything starts: the host,
/// the cores, every head table (keys, values, expected shape; no weights loaded), room in
/// /dev/shm for the pools, the namespace, the frame count.
struct RunPlan<'a> {
    args: &'a RunArgs,
    cfg: PipelineConfig,
    /// This host, in a pipeline across hosts.
    host: Option<&'a str>,
    available: Vec<usize>,
    /// The producer runs on this host (so its recording is made here).
    records_here: bool,
    /// Some process records (`--record`, `[pipeline] record`, a replay, a shadow head).
    recording: bool,
    ns: String,
    frames: u64,
}

impl<'a> RunPlan<'a> {
    fn check(args: &'a RunArgs) -> Result<Self> {
        let cfg = PipelineConfig::load(&args.config)?;
        let host = check_host(&cfg, args.host.as_deref(), args.replay.is_some())?;
        let available = process::available_cores();
        cfg.check_cores(&available)?;
        for h in &cfg.heads {
            // A head of its own (`command`) checks its own table when it starts.
            if h.command.is_none() {
                head_worker::registry::check_head(h, cfg.head_expected_kv_shape(h)?)?;
            }
        }
        let records_here = host.is_none() || cfg.producer_host() == host;
        let recording = (records_here && (args.record.is_some() || cfg.pipeline.record.is_some()))
            || args.replay.is_some()
            || cfg.heads.iter().any(|h| h.shadow_of.is_some());
        // The shared-memory pools fit in /dev/shm, or nothing starts.
        if let Some(free) = crate::shm::free_bytes("/dev/shm") {
            crate::shm::check(&crate::shm::pools(&cfg, recording)?, free)
                .map_err(anyhow::Error::msg)?;
        }
        let ns = args
            .ns
            .clone()
            .unwrap_or_else(|| cfg.pipeline.namespace.clone());
        shm_types::ServiceNames::new(&ns)?;
        let frames = match &args.replay {
            Some(r) => r.frames,
            None => args.frames.unwrap_or_else(|| cfg.frame_count()),
        };
        if frames == 0 {
            bail!("--frames 0: publish at least one frame");
        }
        Ok(Self {
            args,
            cfg,
            host,
            available,
            records_here,
            recording,
            ns,
            frames,
        })
    }

    /// Whether a process placed on host `h` runs here.
    fn here(&self, h: Option<&str>) -> bool {
        self.host.is_none() || h == self.host
    }

    /// Recorded caches are replayed: no hub computes, wamctl publishes them.
    fn kv_replay(&self) -> bool {
        self.args.replay.as_ref().is_some_and(|r| r.kv)
    }

    /// The run's summary as it starts.
    fn meta(&self) -> RunMeta {
        let cfg = &self.cfg;
        RunMeta {
            config: self.args.config.display().to_string(),
            namespace: self.ns.clone(),
            frames: self.frames,
            rate_hz: cfg.pipeline.rate_hz,
            delivery: cfg.pipeline.delivery.name().into(),
            heads: cfg.heads.iter().map(|h| h.name.clone()).collect(),
            shadow_of: cfg
                .heads
                .iter()
                .filter_map(|h| h.shadow_of.clone().map(|of| (h.name.clone(), of)))
                .collect(),
            host: self.host.map(str::to_string),
            elsewhere: match self.host {
                Some(h) => crate::link::processes_by_host(cfg)
                    .into_iter()
                    .filter(|(_, on)| on != h)
                    .collect(),
                None => BTreeMap::new(),
            },
            ..RunMeta::default()
        }
    }

    /// What the recorder records, and where: a replay's outputs, `--record DIR` (frames, and the
    /// KV with `record_kv`), `[pipeline] record` under the run directory, or, with shadow heads,
    /// the heads' outputs only (a shadow answers nobody but the recorder).
    fn record_spec(&self, run_dir: &Path, shadows: bool) -> Option<RecordSpec> {
        let cfg = &self.cfg;
        let (record_arg, record_cfg) = if self.records_here {
            (&self.args.record, &cfg.pipeline.record)
        } else {
            (&None, &None)
        };
        let outputs_only = |dir: PathBuf| RecordSpec {
            dir,
            frames: false,
            kv: false,
        };
        let everything = |dir: PathBuf| RecordSpec {
            dir,
            frames: true,
            kv: cfg.pipeline.record_kv,
        };
        match (&self.args.replay, record_arg, record_cfg) {
            (Some(_), _, _) => Some(outputs_only(run_dir.join("recording"))),
            (None, Some(dir), _) => Some(everything(dir.clone())),
            (None, None, Some(dir)) => Some(everything(run_dir.join(dir))),
            (None, None, None) if shadows => Some(outputs_only(run_dir.join("shadow"))),
            (None, None, None) => None,
        }
    }

    /// The supervisor of the run's processes, every one started with the same common arguments.
    fn launcher(&self, config_abs: &Path, run_dir: &Path) -> Result<Launcher> {
        let (exits_tx, exits) = crossbeam_channel::unbounded();
        println!(
            "running {} ({} frames at {} Hz, {} delivery, namespace {}) -> {}",
            self.args.config.display(),
            self.frames,
            self.cfg.pipeline.rate_hz,
            self.cfg.pipeline.delivery.name(),
            self.ns,
            run_dir.display()
        );
        Ok(Launcher {
            procs: Vec::new(),
            failures: Vec::new(),
            events: Vec::new(),
            resources: Vec::new(),
            bins: bin_dir()?,
            common: vec![
                "--config".into(),
                config_abs.display().to_string(),
                "--ns".into(),
                self.ns.clone(),
                "--run-dir".into(),
                run_dir.display().to_string(),
            ],
            run_dir: run_dir.to_path_buf(),
            t0: Instant::now(),
            exits_tx,
            exits,
            ticker: crossbeam_channel::tick(supervisor::TICK),
            exited: Vec::new(),
            external_hub: None,
            external_hub_down: None,
        })
    }

    /// The hub, every head, the dock processes of the heads that dock at the hub (beside it, on
    /// its cores), the text encoder (on the hub's host, on its own `[text_encoder] cores` if
    /// given) and the link, those of them that run on this host.
    fn spawn_workers(&self, l: &mut Launcher) -> Result<()> {
        let cfg = &self.cfg;
        let hub_cores = cfg
            .hub
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&self.available, CoreRole::Hub));
        let hub_here = !self.kv_replay() && self.here(cfg.hub_host());
        if hub_here && !cfg.hub.external {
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
            if !self.here(cfg.head_host(h)) {
                continue;
            }
            let cores = h
                .cores
                .clone()
                .unwrap_or_else(|| default_cores(&self.available, CoreRole::Head(i)));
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
        if hub_here {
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
        if let (true, false, Some(te)) = (hub_here, cfg.hub.external, &cfg.text_encoder) {
            l.spawn(Spec {
                name: "text-encoder".into(),
                role: Role::TextEncoder,
                program: Program::Worker("text-encoder"),
                extra: Vec::new(),
                // Unpinned (every core) unless given: it works only while a prompt is new.
                cores: te.cores.clone().unwrap_or_else(|| self.available.clone()),
                supervision: te.supervision,
                config: None,
            })?;
        }
        if let (Some(h), Some(link)) = (self.host, &cfg.link) {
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
        Ok(())
    }

    /// Phase 1: every hub and head has opened its ports (and, on the producer's host of a
    /// pipeline across hosts, every host serves: its processes are ready and its link has bridged
    /// every crossing service, this host's own link included, so that no first frame finds a
    /// link without its ports). `false`: a process failed, wamctl was stopped, or the wait ran
    /// past `ready_timeout_s` (a failure naming what it waited for).
    fn wait_ready(&self, l: &mut Launcher, run_dir: &Path, stop: &StopFlag) -> bool {
        let hosts_serving: Vec<&str> = match self.host {
            Some(_) if self.here(self.cfg.producer_host()) => self.cfg.busy_hosts(),
            _ => Vec::new(),
        };
        let peers_dir = run_dir.join(crate::link::PEERS_DIR);
        let timeout_s = self.cfg.pipeline.ready_timeout_s;
        let external = self.cfg.hub.external && self.here(self.cfg.hub_host());
        let mut hub = if external {
            match super::external_hub::ExternalHub::open(&self.cfg, &self.ns) {
                Ok(h) => {
                    println!(
                        "[hub] external = true: waiting up to {timeout_s} s for an external hub (e.g. wam_client.HubPublisher({:?})) to read the frames and publish the KV",
                        self.ns
                    );
                    Some(h)
                }
                Err(e) => {
                    l.failures
                        .push(format!("cannot open the external hub's channels: {e:#}"));
                    return false;
                }
            }
        } else {
            None
        };
        let hub_ready = |hub: &mut Option<super::external_hub::ExternalHub>| {
            hub.as_mut().is_none_or(|h| h.ready())
        };
        let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
        loop {
            if l.poll() || stop.is_set() {
                return false;
            }
            if l.all_ready()
                && hub_ready(&mut hub)
                && hosts_serving.iter().all(|o| peers_dir.join(o).exists())
            {
                l.external_hub = hub;
                return true;
            }
            if Instant::now() > deadline {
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
                            .map(|o| self.host_not_serving(o)),
                    )
                    .chain((!hub_ready(&mut hub)).then(|| {
                        "the external hub ([hub] external = true: nothing read the frames and published the KV; start it with wam_client.HubPublisher)".to_string()
                    }))
                    .collect();
                l.failures.push(format!(
                    "not ready within {timeout_s} s: {}",
                    waiting.join("; ")
                ));
                return false;
            }
            l.wait();
        }
    }

    /// What a host that does not serve yet is waiting for.
    fn host_not_serving(&self, o: &str) -> String {
        if Some(o) == self.host {
            format!("host {o}'s own link (its crossing services are not bridged yet: see logs/link.log)")
        } else {
            format!(
                "host {o} (not reachable over the link, or its processes not ready: run `wamctl run {} --host {o}` there)",
                self.args.config.display()
            )
        }
    }

    /// Phase 2: the frames. Recorded caches replayed by wamctl itself; or, on a host without the
    /// producer, serving until the producer's host ends the run; or the producer's run, heads
    /// (and a supervised hub) failing and coming back meanwhile.
    fn run_frames(
        &self,
        l: &mut Launcher,
        recorder: Option<&Recorder>,
        stop: &StopFlag,
    ) -> Result<()> {
        if self.kv_replay() {
            if let (Some(r), Some(rec)) = (&self.args.replay, recorder) {
                let published = crate::replay::publish_kv(r, &self.cfg, &self.ns, stop, l)?;
                crate::replay::drain_outputs(rec, published, &self.cfg, stop, l);
            }
            return Ok(());
        }
        if !self.here(self.cfg.producer_host()) {
            // No producer here: serve until the producer's host has gone (the link then exits).
            println!(
                "host {}: serving until the producer's host {} ends the run (Ctrl-C stops here)",
                self.host.unwrap_or("?"),
                self.cfg.producer_host().unwrap_or("?")
            );
            while !(l.poll() || stop.is_set() || l.finished(Role::Link)) {
                l.wait();
            }
            return Ok(());
        }
        self.spawn_producer(l)?;
        self.watch_producer(l, stop);
        Ok(())
    }

    fn spawn_producer(&self, l: &mut Launcher) -> Result<()> {
        let cfg = &self.cfg;
        let cores = cfg
            .producer
            .cores
            .clone()
            .unwrap_or_else(|| default_cores(&self.available, CoreRole::Producer));
        let mut extra = vec!["--frames".into(), self.frames.to_string()];
        if let Some(r) = &self.args.replay {
            extra.extend(r.producer_args());
        }
        l.spawn(Spec {
            name: "producer".into(),
            role: Role::Producer,
            program: Program::Worker("producer"),
            extra,
            cores,
            supervision: Supervision::default(),
            config: None,
        })?;
        if cfg.producer.external {
            println!(
                "[producer] external = true: waiting for an external producer (e.g. the Python client: WamClient({:?})) to publish {} frames; Ctrl-C ends the run",
                self.ns, self.frames
            );
        }
        Ok(())
    }

    /// Supervises until the producer is done. Resources are sampled once warm (the warm-up
    /// frames done, plus a tenth of the run) and at the end (the last figures sampled, each
    /// second, while the processes ran): growth between the two is a leak.
    fn watch_producer(&self, l: &mut Launcher, stop: &StopFlag) {
        let rate = self.cfg.pipeline.rate_hz;
        let warm_after = Duration::from_secs_f64(
            (self.cfg.pipeline.warmup_frames as f64 / rate + 0.1 * self.frames as f64 / rate)
                .max(0.5),
        );
        let producer_start = Instant::now();
        let mut warm_sampled = false;
        let mut last_sample = Instant::now();
        let mut latest: BTreeMap<u32, ResourceSample> = BTreeMap::new();
        while !(l.poll() || stop.is_set()) && l.alive(Role::Producer) {
            l.watch_external_hub();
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
}

/// The run directory (`--run-dir`, else `runs/<timestamp>` with `runs/latest` pointing at it),
/// its subdirectories emptied of a previous run's files, and the pipeline file copied in.
/// Returns it with the pipeline file's absolute path.
fn prepare_run_dir(arg: Option<PathBuf>, config: &Path) -> Result<(PathBuf, PathBuf)> {
    let default_dir = arg.is_none();
    let run_dir = arg.unwrap_or_else(timestamp_dir);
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
    let config_abs = std::fs::canonicalize(config)?;
    std::fs::copy(&config_abs, run_dir.join("config.toml"))?;
    Ok((run_dir, config_abs))
}

/// The recorder's end: what it recorded (samples it let go are an event), and the shadow heads
/// compared with the heads they shadow.
fn finish_recording(
    l: &mut Launcher,
    rec: Recorder,
    spec: &RecordSpec,
    meta: &mut RunMeta,
    run_dir: &Path,
) {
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
    match crate::compare::shadows(&spec.dir, &meta.shadow_of, run_dir) {
        Ok(shadows) => meta.shadows = shadows,
        Err(e) => l
            .failures
            .push(format!("comparing the shadow heads: {e:#}")),
    }
}

/// The summary with the run's failures, restarts, events and resources, the report built from
/// every process's histograms and printed, and the exit code (non-zero when anything failed).
fn report(
    l: Launcher,
    mut meta: RunMeta,
    run_dir: &Path,
    record: Option<RecordSpec>,
) -> Result<RunOutcome> {
    meta.failures = l.failures.clone();
    meta.restarts = l.restarts();
    meta.events = l.events.clone();
    meta.resources = l.resources.clone();
    meta.write(run_dir)?;
    let report = RunReport::build(run_dir)?;
    report.write(run_dir)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn plan<'a>(args: &'a RunArgs, extra: &str) -> RunPlan<'a> {
        let text = format!(
            "[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n[heads.a]\nkind = \"checksum\"\n{extra}"
        );
        RunPlan {
            args,
            cfg: PipelineConfig::parse(&text, Path::new("test.toml")).unwrap(),
            host: None,
            available: vec![0],
            records_here: true,
            recording: false,
            ns: "test".into(),
            frames: 1,
        }
    }

    fn args(record: Option<&str>) -> RunArgs {
        RunArgs {
            config: "test.toml".into(),
            frames: None,
            run_dir: None,
            ns: None,
            record: record.map(PathBuf::from),
            replay: None,
            host: None,
        }
    }

    /// `--record DIR` records everything into DIR; `[pipeline] record` under the run directory,
    /// with the KV when `record_kv`; shadow heads alone record the heads' outputs; nothing else
    /// records at all.
    #[test]
    fn the_recording_follows_the_arguments_then_the_file_then_the_shadows() {
        let run = Path::new("runs/x");
        let a = args(Some("/tmp/rec"));
        let spec = plan(&a, "").record_spec(run, false).unwrap();
        assert_eq!(
            (spec.dir, spec.frames, spec.kv),
            (PathBuf::from("/tmp/rec"), true, false)
        );
        let a = args(None);
        let p = plan(&a, "[pipeline]\nrecord = \"rec\"\nrecord_kv = true\n");
        let spec = p.record_spec(run, true).unwrap();
        assert_eq!(
            (spec.dir, spec.frames, spec.kv),
            (run.join("rec"), true, true)
        );
        let spec = plan(&a, "").record_spec(run, true).unwrap();
        assert_eq!(
            (spec.dir, spec.frames, spec.kv),
            (run.join("shadow"), false, false)
        );
        assert!(plan(&a, "").record_spec(run, false).is_none());
        // A host without the producer records nothing of its own.
        let a = args(Some("/tmp/rec"));
        let mut p = plan(&a, "");
        p.records_here = false;
        assert!(p.record_spec(run, false).is_none());
    }
}
