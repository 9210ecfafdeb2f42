//! `[pipeline.link]`: a pipeline across hosts, bridged by iceoryx2's Zenoh link, and the `host`
//! key of the hub, the producer and every head.
//!
//! ```toml
//! [pipeline.link]
//! peer_timeout_s = 10          # a host without the producer ends its run this long after the
//!                              # producer's host went away
//! restart = "on-failure"       # the link process's supervision (default on-failure, 10 restarts)
//! [pipeline.link.hosts.gpu]
//! listen = ["tcp/0.0.0.0:7447"]            # Zenoh endpoints this host listens on
//! [pipeline.link.hosts.robot]
//! connect = ["tcp/gpu.local:7447"]         # Zenoh endpoints this host connects to
//! domain = "wam_robot_"                    # optional: the iceoryx2 prefix of this host's
//!                                          # processes (two "hosts" on one machine)
//! [hub]
//! host = "gpu"
//! [heads.action]
//! host = "robot"
//! ```
//!
//! Which services cross follows from where their writers and readers run: `<ns>/frames` when
//! the producer and the hub are on different hosts, `<ns>/kv` when a head is on another host
//! than the hub, `<ns>/heads/NAME/out` when head NAME is on another host than the producer;
//! each with its wake-up event service `<service>/ready`.

use super::*;
use std::collections::BTreeMap;

/// `[pipeline.link]`, checked.
#[derive(Debug, Clone, Serialize)]
pub struct LinkSection {
    /// Every host of the pipeline, by name.
    pub hosts: BTreeMap<String, LinkHost>,
    /// The link process's restart policy on each host (default `on-failure`, 10 restarts).
    pub supervision: Supervision,
    /// A host without the producer ends its run once the producer's host has been gone (its
    /// link unreachable) this long, after having been seen.
    pub peer_timeout_s: f64,
}

/// `[pipeline.link.hosts.NAME]`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkHost {
    /// Zenoh endpoints this host's link listens on (`tcp/0.0.0.0:7447`).
    #[serde(default)]
    pub listen: Vec<String>,
    /// Zenoh endpoints of other hosts' links this host's link connects to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// The iceoryx2 prefix (`global.prefix`) of this host's processes; unset: iceoryx2's own
    /// (`iox2_`). Two hosts of one machine need two domains, or they would share /dev/shm.
    pub domain: Option<String>,
}

impl LinkSection {
    /// Parses the `[pipeline.link]` table.
    pub(crate) fn parse(v: toml::Value, path: &Path) -> Result<Self, ConfigError> {
        let invalid = |field: &str, message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            field: field.into(),
            message,
        };
        let toml::Value::Table(mut t) = v else {
            return Err(invalid("pipeline.link", "must be a table".into()));
        };
        let restart_given = t.contains_key("restart");
        let max_given = t.contains_key("max_restarts");
        let mut supervision = Supervision::take(&mut t, "pipeline.link", path)?;
        if !restart_given {
            supervision.restart = Restart::OnFailure;
        }
        if !max_given {
            supervision.max_restarts = 10;
        }
        let peer_timeout_s = match t.remove("peer_timeout_s") {
            None => 10.0,
            Some(toml::Value::Float(f)) if f.is_finite() && f > 0.0 => f,
            Some(toml::Value::Integer(n)) if n > 0 => n as f64,
            Some(other) => {
                return Err(invalid(
                    "pipeline.link.peer_timeout_s",
                    format!("{other} is not a positive number of seconds"),
                ))
            }
        };
        let hosts = match t.remove("hosts") {
            Some(toml::Value::Table(h)) => h
                .into_iter()
                .map(|(name, v)| {
                    let field = format!("pipeline.link.hosts.{name}");
                    services::check_head_name(&name).map_err(|e| {
                        invalid(&field, e.to_string().replace("head name", "host name"))
                    })?;
                    let host: LinkHost =
                        super::deserialize_keyed(v).map_err(|(key, why)| match key {
                            None => invalid(&field, why),
                            Some(key) => invalid(&format!("{field}.{key}"), why),
                        })?;
                    Ok((name, host))
                })
                .collect::<Result<BTreeMap<_, _>, ConfigError>>()?,
            _ => {
                return Err(invalid(
                    "pipeline.link.hosts",
                    "missing: name every host, e.g. [pipeline.link.hosts.gpu] listen = [\"tcp/0.0.0.0:7447\"]"
                        .into(),
                ))
            }
        };
        if let Some(key) = t.keys().next() {
            return Err(invalid(
                &format!("pipeline.link.{key}"),
                "unknown key; expected hosts, peer_timeout_s, restart, max_restarts, restart_backoff_s"
                    .into(),
            ));
        }
        Ok(Self {
            hosts,
            supervision,
            peer_timeout_s,
        })
    }
}

/// A pub-sub service that crosses the link, with the event service that wakes its readers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Crossing {
    /// `<ns>/frames`: the producer and the hub are on different hosts.
    Frames,
    /// `<ns>/kv`: a head is on another host than the hub.
    Kv,
    /// `<ns>/heads/NAME/out`: head NAME is on another host than the producer.
    HeadOutput(String),
    /// `<ns>/heads/NAME/docked`: head NAME docks at the hub (`dock_at = "hub"`) and runs on
    /// another host.
    Docked(String),
}

impl Crossing {
    /// The pub-sub service's name.
    pub fn service(&self, names: &services::ServiceNames) -> String {
        match self {
            Self::Frames => names.frames(),
            Self::Kv => names.kv(),
            Self::HeadOutput(h) => names.head_out(h),
            Self::Docked(h) => names.head_docked(h),
        }
    }
}

impl PipelineConfig {
    /// The hub's host; `None` without a link (everything on this host).
    pub fn hub_host(&self) -> Option<&str> {
        self.hub.host.as_deref()
    }

    /// The producer's host (the hub's unless it names its own).
    pub fn producer_host(&self) -> Option<&str> {
        self.producer.host.as_deref().or(self.hub_host())
    }

    /// The host of head `h` (the hub's unless it names its own).
    pub fn head_host<'a>(&'a self, h: &'a HeadEntry) -> Option<&'a str> {
        h.host.as_deref().or(self.hub_host())
    }

    /// Whether head `h` runs on another host than the hub.
    pub fn head_is_remote(&self, h: &HeadEntry) -> bool {
        self.head_host(h) != self.hub_host()
    }

    /// The services that cross the link, in the order frames, kv, head outputs.
    pub fn crossings(&self) -> Vec<Crossing> {
        if self.link.is_none() {
            return Vec::new();
        }
        let mut v = Vec::new();
        if self.producer_host() != self.hub_host() {
            v.push(Crossing::Frames);
        }
        if self
            .heads
            .iter()
            .any(|h| self.head_is_remote(h) && h.dock_at == DockAt::Head)
        {
            v.push(Crossing::Kv);
        }
        for h in &self.heads {
            if self.head_is_remote(h) && h.dock_at == DockAt::Hub {
                v.push(Crossing::Docked(h.name.clone()));
            }
        }
        for h in &self.heads {
            if self.head_host(h) != self.producer_host() {
                v.push(Crossing::HeadOutput(h.name.clone()));
            }
        }
        v
    }

    /// Whether the pub-sub service of `crossing` is read or written on `host`.
    pub fn crossing_touches(&self, crossing: &Crossing, host: &str) -> bool {
        let on = |h: Option<&str>| h == Some(host);
        let head_here = |name: &str| {
            self.heads
                .iter()
                .any(|h| h.name == name && on(self.head_host(h)))
        };
        match crossing {
            Crossing::Frames => on(self.producer_host()) || on(self.hub_host()),
            Crossing::Kv => on(self.hub_host()) || self.heads.iter().any(|h| on(self.head_host(h))),
            Crossing::Docked(name) => on(self.hub_host()) || head_here(name),
            Crossing::HeadOutput(name) => on(self.producer_host()) || head_here(name),
        }
    }

    /// The hosts that run at least one process.
    pub fn busy_hosts(&self) -> Vec<&str> {
        let mut v: Vec<&str> = [self.hub_host(), self.producer_host()]
            .into_iter()
            .chain(self.heads.iter().map(|h| self.head_host(h)))
            .flatten()
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    pub(crate) fn check_link(&self) -> Result<(), ConfigError> {
        let Some(link) = &self.link else {
            let named = [
                ("hub.host".to_string(), self.hub.host.is_some()),
                ("producer.host".to_string(), self.producer.host.is_some()),
            ]
            .into_iter()
            .chain(
                self.heads
                    .iter()
                    .map(|h| (format!("heads.{}.host", h.name), h.host.is_some())),
            );
            for (field, given) in named {
                if given {
                    return Err(self.invalid(&field, "a host needs a [pipeline.link] table"));
                }
            }
            return Ok(());
        };
        if link.hosts.is_empty() {
            return Err(self.invalid("pipeline.link.hosts", "no host: name at least two"));
        }
        let Some(hub_host) = self.hub_host() else {
            return Err(self.invalid(
                "hub.host",
                format!(
                    "missing: with [pipeline.link] the hub names its host (one of {})",
                    link.hosts.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            ));
        };
        let known = |field: &str, host: &str| -> Result<(), ConfigError> {
            if link.hosts.contains_key(host) {
                Ok(())
            } else {
                Err(self.invalid(
                    field,
                    format!(
                        "{host:?} is not a host of [pipeline.link.hosts] ({})",
                        link.hosts.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                ))
            }
        };
        known("hub.host", hub_host)?;
        if let Some(h) = &self.producer.host {
            known("producer.host", h)?;
        }
        for h in &self.heads {
            if let Some(host) = &h.host {
                known(&format!("heads.{}.host", h.name), host)?;
            }
            if h.shadow_of.is_some() && self.head_is_remote(h) {
                return Err(self.invalid(
                    &format!("heads.{}.host", h.name),
                    "a shadow head runs on the hub's host (its outputs are recorded there)",
                ));
            }
        }
        if self.producer.external && self.producer_host() != self.hub_host() {
            return Err(self.invalid(
                "producer.host",
                "an external producer publishes on the hub's host",
            ));
        }
        if !link.hosts.values().any(|h| !h.listen.is_empty()) {
            return Err(self.invalid(
                "pipeline.link.hosts",
                "no host listens: give one host `listen = [\"tcp/0.0.0.0:7447\"]` and the others `connect`",
            ));
        }
        let mut domains = BTreeMap::new();
        for (name, h) in &link.hosts {
            for e in h.listen.iter().chain(&h.connect) {
                if !e.contains('/') {
                    return Err(self.invalid(
                        &format!("pipeline.link.hosts.{name}"),
                        format!("{e:?} is not a Zenoh endpoint (e.g. \"tcp/127.0.0.1:7447\")"),
                    ));
                }
            }
            if let Some(d) = &h.domain {
                let ok = !d.is_empty()
                    && d.len() <= 32
                    && d.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
                if !ok {
                    return Err(self.invalid(
                        &format!("pipeline.link.hosts.{name}.domain"),
                        format!("{d:?} is not an iceoryx2 prefix: 1 to 32 of A-Z a-z 0-9 '_'"),
                    ));
                }
                if let Some(other) = domains.insert(d.clone(), name.clone()) {
                    return Err(self.invalid(
                        &format!("pipeline.link.hosts.{name}.domain"),
                        format!("{d:?} is host {other:?}'s domain too: one domain per host"),
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\nhost = \"gpu\"\n\
        [heads.a]\nkind = \"checksum\"\nhost = \"robot\"\n[heads.b]\nkind = \"checksum\"\n";
    const LINK: &str =
        "[pipeline.link]\n[pipeline.link.hosts.gpu]\nlisten = [\"tcp/127.0.0.1:7447\"]\n\
        [pipeline.link.hosts.robot]\nconnect = [\"tcp/127.0.0.1:7447\"]\ndomain = \"r_\"\n";

    fn parse(text: &str) -> Result<PipelineConfig, String> {
        PipelineConfig::parse(text, Path::new("p.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn the_crossing_services_follow_the_hosts() {
        let cfg = parse(&format!("{LINK}{BASE}")).unwrap();
        let link = cfg.link.as_ref().unwrap();
        assert_eq!(link.hosts["robot"].domain.as_deref(), Some("r_"));
        assert_eq!(link.supervision.restart, Restart::OnFailure);
        assert_eq!(link.peer_timeout_s, 10.0);
        assert_eq!(
            cfg.head_host(&cfg.heads[1]),
            Some("gpu"),
            "b sits with the hub"
        );
        assert!(cfg.head_is_remote(&cfg.heads[0]) && !cfg.head_is_remote(&cfg.heads[1]));
        assert_eq!(
            cfg.crossings(),
            vec![Crossing::Kv, Crossing::HeadOutput("a".into())]
        );
        assert_eq!(cfg.busy_hosts(), vec!["gpu", "robot"]);
        assert!(cfg.crossing_touches(&Crossing::Kv, "robot"));
        // The producer beside the heads: the frames cross, a's output does not, b's does.
        let cfg = parse(&format!("{LINK}[producer]\nhost = \"robot\"\n{BASE}")).unwrap();
        assert_eq!(
            cfg.crossings(),
            vec![
                Crossing::Frames,
                Crossing::Kv,
                Crossing::HeadOutput("b".into())
            ]
        );
        // One host: nothing crosses.
        let one = BASE
            .replace("host = \"gpu\"\n", "")
            .replace("host = \"robot\"\n", "");
        assert!(parse(&one).unwrap().crossings().is_empty());
    }

    #[test]
    fn link_errors_name_the_key() {
        let err = |text: &str| parse(text).unwrap_err();
        let e = err(BASE);
        assert!(
            e.contains("hub.host") && e.contains("[pipeline.link]"),
            "{e}"
        );
        let e = err(&format!("{LINK}{}", BASE.replace("host = \"gpu\"\n", "")));
        assert!(e.contains("hub.host") && e.contains("missing"), "{e}");
        let e = err(&format!(
            "{LINK}{}",
            BASE.replace("\"robot\"\n[heads.b]", "\"moon\"\n[heads.b]")
        ));
        assert!(e.contains("heads.a.host") && e.contains("\"moon\""), "{e}");
        let e = err(&format!("{}{BASE}", LINK.replace("listen", "connect")));
        assert!(e.contains("no host listens"), "{e}");
        let e = err(&format!("{}{BASE}", LINK.replace("\"r_\"", "\"r-1\"")));
        assert!(e.contains("pipeline.link.hosts.robot.domain"), "{e}");
        let same = LINK.replace(
            "listen = [\"tcp/127.0.0.1:7447\"]\n",
            "listen = [\"tcp/127.0.0.1:7447\"]\ndomain = \"r_\"\n",
        );
        let e = err(&format!("{same}{BASE}"));
        assert!(e.contains("one domain per host"), "{e}");
        let e = err(&format!(
            "{}{BASE}",
            LINK.replace("[pipeline.link]\n", "[pipeline.link]\nport = 3\n")
        ));
        assert!(e.contains("pipeline.link.port"), "{e}");
        let e = err(&format!(
            "{}{BASE}",
            LINK.replace("tcp/127.0.0.1:7447\"]\n[", "7447\"]\n[")
        ));
        assert!(e.contains("not a Zenoh endpoint"), "{e}");
    }
}
