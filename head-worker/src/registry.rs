//! The one table of head kinds: each kind's name and how its head is built. Adding a head is one
//! file in `heads/`, one entry here, and one config table; the list of kinds (in errors and in
//! `wamctl`'s checks) is derived from this table.

use crate::head::{DockedHead, HeadBuildError};
use crate::heads::{action, affordance, checksum, mot, progress};
use shm_types::KvShape;
use wam_runtime::config::HeadEntry;

/// Builds one kind's head from its table, expecting KV of the given shape.
pub type Build = fn(&HeadEntry, KvShape) -> Result<Box<dyn DockedHead>, HeadBuildError>;

/// Every kind this build can run.
pub const REGISTRY: &[(&str, Build)] = &[
    ("checksum", |e, kv| {
        Ok(Box::new(checksum::ChecksumHead::load(e, kv)?))
    }),
    ("action", |e, kv| Ok(Box::new(action::from_entry(e, kv)?))),
    ("mot", |e, kv| Ok(Box::new(mot::from_entry(e, kv)?))),
    ("affordance", |e, kv| {
        Ok(Box::new(affordance::AffordanceHead::from_entry(e, kv)?))
    }),
    ("progress", |e, kv| {
        Ok(Box::new(progress::ProgressHead::from_entry(e, kv)?))
    }),
];

/// The kinds, in the table's order.
pub fn kinds() -> impl Iterator<Item = &'static str> {
    REGISTRY.iter().map(|(k, _)| *k)
}

/// Builds the head of `entry`, expecting KV of `kv` shape.
pub fn build_head(entry: &HeadEntry, kv: KvShape) -> Result<Box<dyn DockedHead>, HeadBuildError> {
    match REGISTRY.iter().find(|(k, _)| *k == entry.kind) {
        Some((_, build)) => build(entry, kv),
        None => Err(HeadBuildError::UnknownKind {
            name: entry.name.clone(),
            kind: entry.kind.clone(),
            known: kinds().collect::<Vec<_>>().join(", "),
        }),
    }
}
