//! The one table of head kinds: each kind's name and how its head is built. Adding a head is one
//! file in `heads/`, one entry here, and one config table; the list of kinds (in errors and in
//! `wamctl`'s checks) is derived from this table.

use crate::construct::parse;
use crate::head::{DockedHead, HeadBuildError};
use crate::heads::{action, affordance, checksum, mot, progress, small};
use shm_types::KvShape;
use wam_runtime::config::HeadEntry;

/// Builds one kind's head from its table, expecting KV of the given shape.
pub type Build = fn(&HeadEntry, KvShape) -> Result<Box<dyn DockedHead>, HeadBuildError>;

/// Checks one kind's table (keys, values, the expected KV shape) without building the head or
/// loading its weights: what `wamctl run` checks before it starts anything.
pub type Check = fn(&HeadEntry, KvShape) -> Result<(), HeadBuildError>;

/// One kind of head.
#[derive(Clone, Copy)]
pub struct Kind {
    pub name: &'static str,
    pub build: Build,
    pub check: Check,
}

/// Every kind this build can run.
pub const REGISTRY: &[Kind] = &[
    Kind {
        name: "checksum",
        build: |e, kv| Ok(Box::new(checksum::ChecksumHead::load(e, kv)?)),
        check: |e, kv| checksum::ChecksumHead::load(e, kv).map(drop),
    },
    Kind {
        name: "action",
        build: |e, kv| Ok(Box::new(action::from_entry(e, kv)?)),
        check: |e, kv| parse::<action::ActionConfig>(e, &kv).map(drop),
    },
    Kind {
        name: "mot",
        build: |e, kv| Ok(Box::new(mot::from_entry(e, kv)?)),
        check: |e, kv| parse::<mot::MotConfig>(e, &kv).map(drop),
    },
    Kind {
        name: "affordance",
        build: |e, kv| Ok(Box::new(affordance::AffordanceHead::from_entry(e, kv)?)),
        check: |e, kv| parse::<small::SmallHeadConfig>(e, &kv).map(drop),
    },
    Kind {
        name: "progress",
        build: |e, kv| Ok(Box::new(progress::ProgressHead::from_entry(e, kv)?)),
        check: |e, kv| parse::<small::SmallHeadConfig>(e, &kv).map(drop),
    },
];

/// The kinds, in the table's order.
pub fn kinds() -> impl Iterator<Item = &'static str> {
    REGISTRY.iter().map(|k| k.name)
}

fn kind<'a>(kinds: &'a [Kind], entry: &HeadEntry) -> Result<&'a Kind, HeadBuildError> {
    kinds
        .iter()
        .find(|k| k.name == entry.kind)
        .ok_or_else(|| HeadBuildError::UnknownKind {
            name: entry.name.clone(),
            kind: entry.kind.clone(),
            known: kinds.iter().map(|k| k.name).collect::<Vec<_>>().join(", "),
        })
}

/// Builds the head of `entry`, expecting KV of `kv` shape.
pub fn build_head(entry: &HeadEntry, kv: KvShape) -> Result<Box<dyn DockedHead>, HeadBuildError> {
    build_head_in(REGISTRY, entry, kv)
}

/// Checks the table of `entry` against `kv` without building the head or loading weights.
pub fn check_head(entry: &HeadEntry, kv: KvShape) -> Result<(), HeadBuildError> {
    check_head_in(REGISTRY, entry, kv)
}

/// [`build_head`] over a table of kinds of the caller's (a program of its own extending
/// [`REGISTRY`]).
pub fn build_head_in(
    kinds: &[Kind],
    entry: &HeadEntry,
    kv: KvShape,
) -> Result<Box<dyn DockedHead>, HeadBuildError> {
    (kind(kinds, entry)?.build)(entry, kv)
}

/// [`check_head`] over a table of kinds of the caller's.
pub fn check_head_in(kinds: &[Kind], entry: &HeadEntry, kv: KvShape) -> Result<(), HeadBuildError> {
    (kind(kinds, entry)?.check)(entry, kv)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hub() -> KvShape {
        KvShape::wan(3, [1, 2, 2], (2, 12), (3, 16)).unwrap()
    }

    /// `kind`'s preset table (`tiny`) with `key = value` set.
    fn entry(kind: &str, key: &str, value: i64) -> HeadEntry {
        let preset = wam_runtime::config::PRESETS
            .iter()
            .find(|(n, _)| *n == "tiny")
            .unwrap()
            .1;
        let t: toml::Table = preset.parse().unwrap();
        let mut table = t["heads"][kind].as_table().unwrap().clone();
        if kind == "mot" {
            // The tiny hub of `hub()`: MoT takes its layers, heads and head_dim.
            table.insert("num_layers".into(), toml::Value::Integer(3));
            table.insert("num_heads".into(), toml::Value::Integer(2));
            table.insert("head_dim".into(), toml::Value::Integer(12));
        }
        table.insert(key.into(), toml::Value::Integer(value));
        HeadEntry {
            name: "h".into(),
            kind: kind.into(),
            table,
            base_dir: ".".into(),
            ..HeadEntry::default()
        }
    }

    /// Zero or inconsistent dims are refused by the check and by the build alike, with the key
    /// and the value named: never a panic.
    #[test]
    fn bad_head_tables_are_refused_by_key() {
        let cases = [
            ("action", "head_dim", 0, "head_dim = 0"),
            ("action", "head_dim", 7, "head_dim = 7: must be even"),
            ("action", "num_heads", 0, "num_heads = 0"),
            ("action", "dim", 0, "dim = 0"),
            ("action", "steps", 0, "steps = 0"),
            ("action", "horizon", 0, "horizon = 0"),
            ("action", "num_layers", 0, "num_layers = 0"),
            ("action", "action_dim", 0, "action_dim = 0"),
            ("mot", "steps", 0, "steps = 0"),
            ("mot", "dim", 0, "dim = 0"),
            ("mot", "num_heads", 3, "hub's layers, heads and head_dim"),
            ("affordance", "head_dim", 0, "head_dim = 0"),
            ("progress", "num_heads", 0, "num_heads = 0"),
            ("progress", "head_dim", 5, "head_dim = 5: must be even"),
        ];
        for (kind, key, value, want) in cases {
            let e = entry(kind, key, value);
            let checked = check_head(&e, hub()).err().map(|e| e.to_string());
            let built = build_head(&e, hub()).err().map(|e| e.to_string());
            for msg in [checked, built] {
                let msg = msg.unwrap_or_else(|| panic!("{kind} {key} = {value} accepted"));
                assert!(
                    msg.contains(want) && msg.contains("heads.h"),
                    "{kind} {key}: {msg}"
                );
            }
        }
        // The tables as shipped pass.
        for kind in ["action", "affordance", "progress"] {
            let e = entry(kind, "seed", 1);
            check_head(&e, hub()).unwrap();
        }
    }

    /// A load failure keeps its typed cause: a weights file without the head's tensors gives
    /// `HeadBuildError::Load` over the dock's missing-tensor error, naming the tensor.
    #[test]
    fn a_head_load_error_keeps_its_typed_cause() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("other.safetensors");
        checkpoint::weights::save_safetensors(
            &path,
            &[("x".into(), vec![1], vec![0.0])],
            false,
            None,
        )
        .unwrap();
        let mut e = entry("progress", "seed", 1);
        e.table.insert(
            "weights".into(),
            toml::Value::String(path.display().to_string()),
        );
        let err = build_head(&e, hub()).err().unwrap();
        let crate::head::HeadBuildError::Load { name, source } = &err else {
            panic!("{err:?}");
        };
        assert_eq!(name, "h");
        assert!(
            matches!(
                **source,
                crate::head::HeadLoadError::Dock(models::fusion::full::DockBuildError::Weights(
                    checkpoint::WeightError::Missing { .. }
                ))
            ),
            "{source:?}"
        );
        assert!(std::error::Error::source(&err).is_some());
        assert!(
            err.to_string().contains("heads.h") && err.to_string().contains("missing"),
            "{err}"
        );
    }
}
