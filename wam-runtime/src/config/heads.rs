//! `[heads.NAME]` tables into [`HeadEntry`]s, process names and default core placement.

use super::*;

pub(crate) fn head_entry(
    name: String,
    v: toml::Value,
    path: &Path,
) -> Result<HeadEntry, ConfigError> {
    let invalid = |field: String, message: String| ConfigError::Invalid {
        path: path.to_path_buf(),
        field,
        message,
    };
    services::check_head_name(&name)
        .map_err(|e| invalid(format!("heads.{name}"), e.to_string()))?;
    let toml::Value::Table(mut table) = v else {
        return Err(invalid(format!("heads.{name}"), "must be a table".into()));
    };
    let kind = match table.remove("kind") {
        Some(toml::Value::String(k)) => k,
        Some(_) => {
            return Err(invalid(
                format!("heads.{name}.kind"),
                "must be a string".into(),
            ))
        }
        None => {
            return Err(invalid(
                format!("heads.{name}.kind"),
                "missing: every head needs a kind (\"checksum\", \"action\", ...)".into(),
            ))
        }
    };
    let cores = match table.remove("cores") {
        None => None,
        Some(v) => Some(
            v.try_into::<Vec<usize>>()
                .map_err(|e| invalid(format!("heads.{name}.cores"), e.message().to_string()))?,
        ),
    };
    let hub_preset = match table.remove("hub_preset") {
        None => None,
        Some(toml::Value::String(s)) => Some(s),
        Some(_) => {
            return Err(invalid(
                format!("heads.{name}.hub_preset"),
                "must be a string".into(),
            ))
        }
    };
    let supervision = Supervision::take(&mut table, &format!("heads.{name}"), path)?;
    let test_delay_ms = match table.remove("test_delay_ms") {
        None => 0.0,
        Some(toml::Value::Float(f)) if f.is_finite() && (0.0..=60_000.0).contains(&f) => f,
        Some(toml::Value::Integer(n)) if (0..=60_000).contains(&n) => n as f64,
        Some(other) => {
            return Err(invalid(
                format!("heads.{name}.test_delay_ms"),
                format!("{other} is not a delay in [0, 60000] ms"),
            ))
        }
    };
    let precision = match table.remove("precision") {
        None => Precision::default(),
        Some(v) => v.try_into::<Precision>().map_err(|_| {
            invalid(
                format!("heads.{name}.precision"),
                "must be \"bf16\" or \"f32\"".into(),
            )
        })?,
    };
    let command = match table.remove("command") {
        None => None,
        Some(toml::Value::Array(a)) if !a.is_empty() && a.iter().all(|v| v.is_str()) => {
            let base = path.parent().unwrap_or(Path::new("."));
            let mut argv: Vec<String> = a
                .iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect();
            let program = Path::new(&argv[0]);
            if program.is_relative() && argv[0].contains('/') {
                argv[0] = base.join(program).display().to_string();
            }
            Some(argv)
        }
        Some(other) => {
            return Err(invalid(
                format!("heads.{name}.command"),
                format!(
                    "{other} is not a non-empty array of strings (the program, then its arguments)"
                ),
            ))
        }
    };
    // A key naming another entry of the pipeline (a head, a host): a string, or an error that
    // names the key and what it should name.
    let mut take_name = |key: &str, what: &str| match table.remove(key) {
        None => Ok(None),
        Some(toml::Value::String(s)) => Ok(Some(s)),
        Some(other) => Err(invalid(
            format!("heads.{name}.{key}"),
            format!("{other} is not the name of {what}"),
        )),
    };
    let shadow_of = take_name("shadow_of", "a head")?;
    let host = take_name("host", "a host of [pipeline.link.hosts]")?;
    let dock_at = match table.remove("dock_at") {
        None => DockAt::default(),
        Some(v) => v.try_into::<DockAt>().map_err(|_| {
            invalid(
                format!("heads.{name}.dock_at"),
                "must be \"head\" or \"hub\"".into(),
            )
        })?,
    };
    if dock_at == DockAt::Hub && command.is_some() {
        return Err(invalid(
            format!("heads.{name}.dock_at"),
            "a head of its own (`command`) docks in its own process".into(),
        ));
    }
    let accept_synthetic = match table.remove("accept_synthetic") {
        None => false,
        Some(toml::Value::Boolean(b)) => b,
        Some(other) => {
            return Err(invalid(
                format!("heads.{name}.accept_synthetic"),
                format!("{other} is not true or false"),
            ))
        }
    };
    if let Some(p) = table.remove("preset") {
        let toml::Value::String(p) = p else {
            return Err(invalid(
                format!("heads.{name}.preset"),
                "must be a string".into(),
            ));
        };
        let preset = preset_table(&p).ok_or_else(|| ConfigError::UnknownPreset {
            path: path.to_path_buf(),
            field: format!("heads.{name}.preset"),
            name: p.clone(),
        })?;
        let Some(toml::Value::Table(base)) =
            preset.get("heads").and_then(|h| h.get(&kind)).cloned()
        else {
            return Err(invalid(
                format!("heads.{name}.preset"),
                format!("preset {p:?} has no [heads.{kind}] table"),
            ));
        };
        let mut merged = base;
        for (k, v) in table {
            merged.insert(k, v);
        }
        table = merged;
    }
    Ok(HeadEntry {
        name,
        kind,
        cores,
        hub_preset,
        supervision,
        test_delay_ms,
        precision,
        accept_synthetic,
        command,
        shadow_of,
        host,
        dock_at,
        table,
        base_dir: path.parent().unwrap_or(Path::new(".")).to_path_buf(),
    })
}

/// The process that docks head `head` beside the hub (`dock_at = "hub"`).
pub fn dock_process_name(head: &str) -> String {
    format!("dock-{head}")
}

/// The process names of a pipeline: `producer`, `hub`, `head-<name>`.
pub fn head_process_name(head: &str) -> String {
    format!("head-{head}")
}

/// Default core placement on `available` cores: the hub gets the last core (it computes the most),
/// heads are spread round-robin from the first, the producer shares the first.
pub fn default_cores(available: &[usize], role: CoreRole) -> Vec<usize> {
    let n = available.len().max(1);
    let pick = |i: usize| vec![available.get(i % n).copied().unwrap_or(0)];
    match role {
        CoreRole::Producer => pick(0),
        CoreRole::Hub => pick(n - 1),
        CoreRole::Head(i) => pick(i),
    }
}

/// Which process a core placement is for.
#[derive(Debug, Clone, Copy)]
pub enum CoreRole {
    Producer,
    Hub,
    /// The i-th configured head.
    Head(usize),
}
