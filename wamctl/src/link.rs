//! `wamctl link`: one host's end of a pipeline across hosts (`[pipeline.link]`).
//!
//! It runs iceoryx2's link (`iceoryx2-link`) over a Zenoh tunnel (`iceoryx2-link-tunnel`,
//! `iceoryx2-integrations-zenoh-link-carrier`) in this process: the services that cross
//! ([`PipelineConfig::crossings`]) and their `/ready` events are carried between this host's
//! iceoryx2 domain and the other hosts', and nothing else (the link's filter admits only them).
//! `wamctl run --host NAME` starts it after this host's processes and supervises it like a head
//! (`[pipeline.link] restart`, default `on-failure`).
//!
//! - Across the link nothing is zero-copy: a sample is copied into a Zenoh put, carried
//!   reliably, and copied into a sample loaned from the mirror service on the other host.
//! - `lossless` delivery: the link's Zenoh publishers block instead of dropping when the network
//!   is behind (`qos/publication` congestion control `block`), so nothing is lost on the wire;
//!   a host that falls behind by more than the carrier's inbox (64 samples a service) loses the
//!   excess (logged by the carrier, counted as drops by the reader).
//! - Readiness: once every process of this host (the producer aside) is ready and every crossing
//!   service is bridged (its ports open, its Zenoh subscriber declared), the link declares the
//!   liveliness token `wam/<ns>/host/<host>`; it follows every host's token, its own included,
//!   into `<run_dir>/peers/<host>`, which `wamctl run` on the producer's host waits for, for
//!   every host, before it starts the producer.
//! - End of a run: on a host without the producer the run ends when the producer's host has
//!   been gone `[pipeline.link] peer_timeout_s` after having been seen: the link exits 0.

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory;
use iceoryx2::service::service_hash::ServiceHash;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use shm_types::qos::{self, ChannelQos};
use shm_types::{FrameHeader, HeadOutputHeader, KvHeader, ServiceNames};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wam_runtime::config::{dock_process_name, head_process_name, Crossing, DockAt, PipelineConfig};
use wam_runtime::process;
use wam_runtime::wait::{serve_loop, Step, Wakeup};
use wam_runtime::StopFlag;
use zenoh::Wait;

/// The process name of this host's link in the run directory (`logs/link.log`, `ready/link`).
pub const LINK_PROCESS: &str = "link";
/// Where the link writes which other hosts it sees (one empty file per host present).
pub const PEERS_DIR: &str = "peers";
/// How often the link lists the local services and the other hosts' offers.
const DISCOVERY_PERIOD: Duration = Duration::from_millis(100);

#[derive(clap::Args)]
pub struct LinkArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub host: String,
    #[arg(long)]
    pub ns: String,
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Cores to pin to (comma-separated; empty: not pinned).
    #[arg(long, default_value = "")]
    pub cores: CoreList,
}

/// `--cores 0,1` (empty: none).
#[derive(Debug, Clone, Default)]
pub struct CoreList(pub Vec<usize>);

impl std::str::FromStr for CoreList {
    type Err = String;

    fn from_str(list: &str) -> Result<Self, String> {
        list.split(',')
            .filter(|c| !c.trim().is_empty())
            .map(|c| {
                c.trim()
                    .parse()
                    .map_err(|_| format!("--cores {list:?}: {c:?} is not a core number"))
            })
            .collect::<Result<_, _>>()
            .map(CoreList)
    }
}

/// The channels of this host that cross, opened with room for the link (one more reader, one
/// more publisher; one more reader again where `recording`). Held for as long as the services
/// must keep these settings: `wamctl run` opens them before any process starts, so that the
/// hub, the heads and the producer open them, not create them.
pub struct CrossingChannels {
    pub hashes: Vec<(String, ServiceHash)>,
    /// Frames (bytes), then the KV and docked caches (f32 words), then head outputs.
    _bytes: Vec<qos::Channel<u8, FrameHeader>>,
    _caches: Vec<qos::Channel<f32, KvHeader>>,
    _outputs: Vec<qos::Channel<f32, HeadOutputHeader>>,
}

/// Opens `name` under `qos`, keeps its port factory in `into`, and returns its hash.
fn hold<T, H>(
    node: &Node<qos::Ipc>,
    name: &str,
    qos: &ChannelQos,
    into: &mut Vec<qos::Channel<T, H>>,
) -> Result<ServiceHash>
where
    T: std::fmt::Debug + ZeroCopySend + 'static,
    H: std::fmt::Debug + ZeroCopySend + Default + 'static,
{
    let channel = qos::open_channel::<T, H>(node, name, qos)?;
    let hash = *channel.service_hash();
    into.push(channel);
    Ok(hash)
}

impl CrossingChannels {
    pub fn open(
        cfg: &PipelineConfig,
        node: &Node<qos::Ipc>,
        names: &ServiceNames,
        host: &str,
        recording: bool,
    ) -> Result<Self> {
        let delivery = cfg.pipeline.delivery;
        let room = |q: ChannelQos| {
            let q = q.plus_link();
            if recording {
                q.plus_reader()
            } else {
                q
            }
        };
        let mut held = Self {
            hashes: Vec::new(),
            _bytes: Vec::new(),
            _caches: Vec::new(),
            _outputs: Vec::new(),
        };
        for c in crossings_of(cfg, host) {
            let name = c.service(names);
            let hash = match &c {
                Crossing::Frames => hold(
                    node,
                    &name,
                    &room(ChannelQos::frames(delivery)),
                    &mut held._bytes,
                )?,
                Crossing::Kv => hold(
                    node,
                    &name,
                    &room(ChannelQos::new(delivery, cfg.heads.len())),
                    &mut held._caches,
                )?,
                Crossing::Docked(_) => hold(
                    node,
                    &name,
                    &room(ChannelQos::docked(delivery)),
                    &mut held._caches,
                )?,
                Crossing::HeadOutput(_) => hold(
                    node,
                    &name,
                    &room(ChannelQos::head_output(delivery)),
                    &mut held._outputs,
                )?,
            };
            held.hashes.push((name, hash));
        }
        Ok(held)
    }
}

/// The crossings whose service is read or written on `host`.
pub fn crossings_of(cfg: &PipelineConfig, host: &str) -> Vec<Crossing> {
    cfg.crossings()
        .into_iter()
        .filter(|c| cfg.crossing_touches(c, host))
        .collect()
}

/// Every process of a pipeline across hosts and its host (the links aside).
pub fn processes_by_host(cfg: &PipelineConfig) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    let mut put = |process: String, host: Option<&str>| {
        if let Some(h) = host {
            m.insert(process, h.to_string());
        }
    };
    put("hub".into(), cfg.hub_host());
    put("producer".into(), cfg.producer_host());
    for h in &cfg.heads {
        put(head_process_name(&h.name), cfg.head_host(h));
        if h.dock_at == DockAt::Hub {
            put(dock_process_name(&h.name), cfg.hub_host());
        }
    }
    m
}

/// The processes `wamctl run --host host` starts (the link aside).
pub fn processes_on(cfg: &PipelineConfig, host: &str) -> Vec<String> {
    processes_by_host(cfg)
        .into_iter()
        .filter(|(_, on)| on == host)
        .map(|(p, _)| p)
        .collect()
}

/// The Zenoh session of `host`: peer mode on the configured endpoints only (no multicast
/// scouting, so that two pipelines on one network never meet), a connect that keeps retrying
/// in the background, and in `lossless` delivery publishers that block rather than drop.
fn zenoh_config(cfg: &PipelineConfig, host: &str) -> Result<zenoh::Config> {
    let link = cfg
        .link
        .as_ref()
        .ok_or_else(|| anyhow!("{}: no [pipeline.link] table", cfg.path.display()))?;
    let me = link.hosts.get(host).ok_or_else(|| {
        anyhow!(
            "{}: host {host:?} is not in [pipeline.link.hosts] ({})",
            cfg.path.display(),
            link.hosts.keys().cloned().collect::<Vec<_>>().join(", ")
        )
    })?;
    let mut z = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    let mut set = |key: &str, value: String| {
        z.insert_json5(key, &value)
            .map_err(|e| anyhow!("the Zenoh setting {key} = {value}: {e}"))
    };
    set("mode", "\"peer\"".into())?;
    set("scouting/multicast/enabled", "false".into())?;
    set("listen/endpoints", json(&me.listen))?;
    set("connect/endpoints", json(&me.connect))?;
    if cfg.pipeline.delivery == shm_types::Delivery::Lossless {
        set(
            "qos/publication",
            r#"[{key_exprs: ["iox2/**"], config: {congestion_control: "block"}}]"#.into(),
        )?;
    }
    Ok(z)
}

/// The liveliness key of `host`'s link once its processes are ready.
fn host_key(ns: &str, host: &str) -> String {
    format!("wam/{ns}/host/{host}")
}

pub fn run(args: LinkArgs) -> Result<i32> {
    process::init_logging(LINK_PROCESS);
    let cfg = PipelineConfig::load(&args.config)?;
    let Some(link_cfg) = cfg.link.clone() else {
        bail!(
            "{}: no [pipeline.link] table: this pipeline runs on one host",
            args.config.display()
        );
    };
    if std::env::var_os(process::DOMAIN_ENV).is_none() {
        if let Some(domain) = link_cfg
            .hosts
            .get(&args.host)
            .and_then(|h| h.domain.clone())
        {
            // Single-threaded here: nothing else reads the environment yet.
            std::env::set_var(process::DOMAIN_ENV, domain);
        }
    }
    process::pin_to_cores(&args.cores.0).map_err(|e| anyhow!(e))?;
    let stop = StopFlag::install()?;
    let names = ServiceNames::new(&args.ns)?;
    let crossings = crossings_of(&cfg, &args.host);
    let admitted: BTreeSet<String> = crossings
        .iter()
        .flat_map(|c| {
            let s = c.service(&names);
            [ServiceNames::ready(&s), s]
        })
        .collect();
    tracing::info!(
        host = args.host,
        "carrying {}",
        admitted.iter().cloned().collect::<Vec<_>>().join(", ")
    );
    let node = process::create_node(&format!("link-{}", args.host))?;
    let channels = CrossingChannels::open(&cfg, &node, &names, &args.host, false)?;
    // The link's own listeners on the crossing `/ready` events wake it for local samples; the
    // tunnel's wake (a process-local service) wakes a helper thread, which notifies the private
    // event `<ns>/link/<host>/wake` (admitted by no filter) that the same WaitSet listens to.
    let wake_name = format!("{}/link/{}/wake", args.ns, args.host);
    let zcfg = zenoh_config(&cfg, &args.host)?;
    let session = zenoh::open(zcfg)
        .wait()
        .map_err(|e| anyhow!("cannot open the Zenoh session of host {}: {e}", args.host))?;
    let carrier = ZenohCarrier::open(session.clone())
        .map_err(|e| anyhow!("cannot create the Zenoh carrier: {e}"))?;
    let tunnel = iceoryx2_link_tunnel::Tunnel::new(carrier, process::iox2_config());
    let filter = admitted.clone();
    let mut link = iceoryx2_link::Link::new(node, tunnel)
        .with_filter(move |name| filter.contains(name.as_str()));
    let tunnel_wake = link
        .listener()
        .map_err(|e| anyhow!("cannot create the link's wake service: {e}"))?;
    let wake_notifier = qos::notifier(link.node(), &wake_name)?;
    let mut listeners = vec![qos::listener(link.node(), &wake_name)?];
    for c in &crossings {
        listeners.push(qos::listener(link.node(), &c.service(&names))?);
    }
    let helper = spawn_wake_helper(tunnel_wake, wake_notifier, stop.clone())?;

    // The other hosts' tokens, as Zenoh reports them.
    let peers: Arc<Mutex<BTreeMap<String, bool>>> = Arc::default();
    let prefix = format!("wam/{}/host/", args.ns);
    let _peer_watch = {
        let peers = Arc::clone(&peers);
        let prefix = prefix.clone();
        session
            .liveliness()
            .declare_subscriber(format!("{prefix}*"))
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                if let Some(host) = key.strip_prefix(&prefix) {
                    let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                    if let Ok(mut p) = peers.lock() {
                        p.insert(host.to_string(), alive);
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow!("cannot follow the other hosts' links: {e}"))?
    };
    let peers_dir = reset_peers_dir(&args.run_dir)?;
    process::mark_ready(&args.run_dir, LINK_PROCESS)?;

    // The producer starts only once every host serves: it is not waited for.
    let local: Vec<String> = processes_on(&cfg, &args.host)
        .into_iter()
        .filter(|p| p != "producer")
        .collect();
    let mut producer = ProducerWatch::new(
        cfg.producer_host().filter(|h| *h != args.host.as_str()),
        Duration::from_secs_f64(link_cfg.peer_timeout_s),
    );
    let mut token: Option<zenoh::liveliness::LivelinessToken> = None;
    let mut seen: BTreeMap<String, bool> = BTreeMap::new();
    let mut last_discovery: Option<Instant> = None;
    let mut failures = 0u64;
    let mut ended = false;
    let listener_refs: Vec<&iceoryx2::port::listener::Listener<qos::Ipc>> =
        listeners.iter().collect();
    let outcome = serve_loop(
        &listener_refs,
        Wakeup::Waitset,
        &stop,
        || -> Result<Step> {
            let now = Instant::now();
            if last_discovery.is_none_or(|t| now.duration_since(t) >= DISCOVERY_PERIOD) {
                last_discovery = Some(now);
                if let Err(e) = link.discover() {
                    failures += 1;
                    tracing::warn!("link discovery failed ({e}); trying again");
                }
                if token.is_none() && ready_to_serve(&args.run_dir, &local, &link, &channels) {
                    let key = host_key(&args.ns, &args.host);
                    let t = session
                        .liveliness()
                        .declare_token(key.clone())
                        .wait()
                        .map_err(|e| anyhow!("cannot declare {key}: {e}"))?;
                    tracing::info!(host = args.host, "every process here is ready and every crossing service bridged: declared {key}");
                    token = Some(t);
                }
                let now_peers = peers.lock().map(|p| p.clone()).unwrap_or_default();
                if now_peers != seen {
                    mirror_peers(&now_peers, &peers_dir);
                    seen = now_peers;
                }
                if producer.gone(now, &seen) {
                    tracing::info!(
                        "the producer's host {:?} has been gone {:.1} s: the run is over",
                        producer.host.as_deref().unwrap_or("?"),
                        producer.timeout.as_secs_f64()
                    );
                    ended = true;
                    return Ok(Step::Stop);
                }
            }
            if let Err(e) = link.propagate() {
                failures += 1;
                tracing::warn!("link propagation failed ({e}); the link goes on");
            }
            let next = last_discovery.map_or(Duration::ZERO, |t| {
                DISCOVERY_PERIOD.saturating_sub(t.elapsed())
            });
            Ok(Step::Wait(next.max(Duration::from_millis(1))))
        },
    );
    stop.set();
    let _ = helper.join();
    drop(token);
    if let Err(e) = outcome {
        bail!("the link stopped: {e}");
    }
    if failures > 0 {
        tracing::warn!(failures, "link cycles that failed over the run");
    }
    if ended {
        tracing::info!("link of host {} ends with the run", args.host);
    }
    Ok(0)
}

/// The thread that turns the tunnel's wake (a process-local service) into a notification on the
/// link's private event, which the link's WaitSet listens to.
fn spawn_wake_helper(
    tunnel_wake: iceoryx2::port::listener::Listener<iceoryx2::service::local_threadsafe::Service>,
    wake_notifier: iceoryx2::port::notifier::Notifier<qos::Ipc>,
    stop: StopFlag,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("link-wake".into())
        .spawn(move || {
            while !stop.is_set() {
                let mut woken = false;
                match tunnel_wake.timed_wait(|_| woken = true, Duration::from_millis(100)) {
                    Ok(_) => {
                        if woken {
                            let _ = wake_notifier.notify();
                        }
                    }
                    Err(e) => {
                        tracing::error!("the link's wake listener failed: {e:?}");
                        break;
                    }
                }
            }
        })
}

/// `<run_dir>/peers/`, emptied: one file per host reachable over the link, for `wamctl run`.
fn reset_peers_dir(run_dir: &Path) -> Result<PathBuf> {
    let peers_dir = run_dir.join(PEERS_DIR);
    std::fs::create_dir_all(&peers_dir)
        .with_context(|| format!("cannot create {}", peers_dir.display()))?;
    for e in std::fs::read_dir(&peers_dir)?.flatten() {
        let _ = std::fs::remove_file(e.path());
    }
    Ok(peers_dir)
}

/// The other hosts as Zenoh reports them, mirrored as files in `peers_dir` (and logged).
fn mirror_peers(peers: &BTreeMap<String, bool>, peers_dir: &Path) {
    for (host, alive) in peers {
        let f = peers_dir.join(host);
        if *alive {
            let _ = std::fs::write(&f, b"");
            tracing::info!(host, "host reachable over the link");
        } else {
            let _ = std::fs::remove_file(&f);
            tracing::warn!(host, "host no longer reachable over the link");
        }
    }
}

/// On a host without the producer: the run is over once the producer's host, seen once, has
/// been gone for `timeout` (the producer starts only once every host serves, so it is not
/// waited for before it is first seen).
struct ProducerWatch {
    /// The producer's host, where it is another host.
    host: Option<String>,
    timeout: Duration,
    seen: bool,
    gone_since: Option<Instant>,
}

impl ProducerWatch {
    fn new(host: Option<&str>, timeout: Duration) -> Self {
        Self {
            host: host.map(str::to_string),
            timeout,
            seen: false,
            gone_since: None,
        }
    }

    /// Whether the producer's host has been gone `timeout` by `now`, given the hosts alive.
    fn gone(&mut self, now: Instant, alive: &BTreeMap<String, bool>) -> bool {
        let Some(host) = &self.host else {
            return false;
        };
        if alive.get(host).copied().unwrap_or(false) {
            self.seen = true;
            self.gone_since = None;
            return false;
        }
        if !self.seen {
            return false;
        }
        let since = *self.gone_since.get_or_insert(now);
        now.duration_since(since) >= self.timeout
    }
}

/// Whether this host serves: its processes are ready and every crossing service is bridged.
fn ready_to_serve<B>(
    run_dir: &Path,
    local: &[String],
    link: &iceoryx2_link::Link<qos::Ipc, B>,
    channels: &CrossingChannels,
) -> bool
where
    B: iceoryx2_link_backend::Backend<qos::Ipc>,
{
    local.iter().all(|p| run_dir.join("ready").join(p).exists())
        && channels
            .hashes
            .iter()
            .all(|(_, h)| link.bridges().contains(h))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The run ends only after the producer's host was seen and then gone for the timeout; a
    /// host that comes back resets the clock; the producer's own host never waits for itself.
    #[test]
    fn the_run_ends_when_the_producer_host_has_been_gone_long_enough() {
        let t0 = Instant::now();
        let s = Duration::from_secs(1);
        let alive = |up: bool| BTreeMap::from([("a".to_string(), up)]);
        let mut w = ProducerWatch::new(Some("a"), 2 * s);
        assert!(!w.gone(t0, &alive(false)), "never seen: not waited for");
        assert!(!w.gone(t0 + s, &alive(true)));
        assert!(!w.gone(t0 + 2 * s, &alive(false)));
        assert!(!w.gone(t0 + 3 * s, &alive(true)), "back: the clock resets");
        assert!(!w.gone(t0 + 4 * s, &alive(false)));
        assert!(!w.gone(t0 + 5 * s, &BTreeMap::new()));
        assert!(w.gone(t0 + 6 * s, &alive(false)));
        let mut own = ProducerWatch::new(None, s);
        assert!(!own.gone(t0 + 10 * s, &alive(false)));
    }
}
