//! The docking interface every head implements, and the registry of head kinds.

use shm_types::{KvCacheView, KvShape, OutputStatus};
use wam_runtime::config::HeadEntry;

/// What a head reports about one output besides its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadOutcome {
    pub status: OutputStatus,
    /// Bytes of shared-memory KV the head read.
    pub kv_bytes_read: u64,
}

/// A head failed on one frame (the process logs it, flags nothing and goes on).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct HeadError(pub String);

/// A head docked on the hub's KV cache. `Send`: the serve loop runs `forward` on a thread of
/// rayon's pool (`dit::on_pool`), so that the head's own parallel splits are cheap forks.
pub trait DockedHead: Send {
    /// The config `kind` that builds it.
    fn kind(&self) -> &'static str;

    /// The KV shape it needs; the process refuses to dock on any other (naming both shapes).
    fn expected_kv(&self) -> &KvShape;

    /// The shape of every output (fixed: the output channel's samples are sized from it).
    fn output_shape(&self) -> &[u32];

    /// Values per output.
    fn output_len(&self) -> usize {
        self.output_shape().iter().map(|&d| d as usize).product()
    }

    /// Reads one frame's KV in place and fills `out` (`output_len()` values, in shared memory).
    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError>;
}

/// Building a head from its table failed.
#[derive(Debug, thiserror::Error)]
pub enum HeadBuildError {
    #[error("heads.{name}: unknown kind {kind:?}; known kinds: {known}")]
    UnknownKind {
        name: String,
        kind: String,
        known: String,
    },
    #[error("heads.{name}: {message}")]
    Config { name: String, message: String },
}

/// The keys every computing head's table shares: where its weights come from, the seed of its
/// init (and noise), and its threads.
pub trait HeadTable: serde::de::DeserializeOwned {
    /// `weights`: a checkpoint path, relative to the pipeline file until [`construct`] resolves it.
    fn weights_mut(&mut self) -> &mut Option<std::path::PathBuf>;
    fn seed(&self) -> u64;
    /// `threads`; unset: one per pinned core, else one.
    fn threads(&self) -> Option<usize>;
    /// Resolves the table's other relative paths against the pipeline file's directory.
    fn resolve_paths(&mut self, _base_dir: &std::path::Path) {}
}

/// The one construction path of the computing heads: parses `entry`'s table into `C`, resolves
/// its paths against the pipeline file, picks its threads, opens its weights (checkpoint or
/// seeded init) at the head's `precision` and hands all of it to `load` with the hub's KV shape
/// `kv`.
pub fn construct<C, T, E>(
    entry: &HeadEntry,
    kv: KvShape,
    load: impl FnOnce(&mut dyn dit::WeightSource, C, KvShape, usize) -> Result<T, E>,
) -> Result<T, HeadBuildError>
where
    C: HeadTable,
    E: std::fmt::Display,
{
    let err = |message: String| HeadBuildError::Config {
        name: entry.name.clone(),
        message,
    };
    let mut cfg: C = toml::Value::Table(entry.table.clone())
        .try_into()
        .map_err(|e: toml::de::Error| err(e.message().to_string()))?;
    let weights = cfg.weights_mut();
    *weights = weights.take().map(|p| entry.base_dir.join(p));
    cfg.resolve_paths(&entry.base_dir);
    let threads = cfg
        .threads()
        .unwrap_or_else(|| entry.cores.as_ref().map_or(1, Vec::len));
    let mut w = open_weights(entry, cfg.weights_mut().clone().as_deref(), cfg.seed())?;
    tracing::info!(head = entry.name, "precision: {}", entry.precision);
    let mut w = dit::WithPrecision::new(w.as_mut(), entry.precision);
    load(&mut w, cfg, kv, threads).map_err(|e| err(e.to_string()))
}

/// The weights of head `entry`: its checkpoint (`path`, already resolved against the pipeline
/// file), else the seeded init with `seed`; the log says which.
fn open_weights(
    entry: &HeadEntry,
    path: Option<&std::path::Path>,
    seed: u64,
) -> Result<Box<dyn dit::WeightSource>, HeadBuildError> {
    match path {
        Some(p) => {
            let f = dit::SafetensorsFile::open(p).map_err(|e| HeadBuildError::Config {
                name: entry.name.clone(),
                message: e.to_string(),
            })?;
            tracing::info!(head = entry.name, "weights: {}", p.display());
            Ok(Box::new(f))
        }
        None => {
            tracing::info!(
                head = entry.name,
                seed,
                "weights: none given (weights): seeded-random init"
            );
            Ok(Box::new(dit::Seeded::new(seed)))
        }
    }
}

/// [`HeadTable`] for a config struct with `weights`, `seed` and `threads` fields.
#[macro_export]
macro_rules! head_table {
    ($t:ty) => {
        $crate::head_table!($t, |_cfg, _base| {});
    };
    ($t:ty, |$cfg:ident, $base:ident| $resolve:block) => {
        impl $crate::head::HeadTable for $t {
            fn weights_mut(&mut self) -> &mut Option<std::path::PathBuf> {
                &mut self.weights
            }
            fn seed(&self) -> u64 {
                self.seed
            }
            fn threads(&self) -> Option<usize> {
                self.threads
            }
            fn resolve_paths(&mut self, base_dir: &std::path::Path) {
                let ($cfg, $base) = (self, base_dir);
                $resolve
            }
        }
    };
}

/// Kinds that this build can run.
pub const KINDS: &[&str] = &["checksum", "action", "mot", "affordance", "progress"];

/// Builds the head of `entry`, expecting KV of `kv` shape.
pub fn build_head(entry: &HeadEntry, kv: KvShape) -> Result<Box<dyn DockedHead>, HeadBuildError> {
    match entry.kind.as_str() {
        "checksum" => Ok(Box::new(crate::heads::checksum::ChecksumHead::load(
            entry, kv,
        )?)),
        "action" => Ok(Box::new(crate::heads::action::from_entry(entry, kv)?)),
        "mot" => Ok(Box::new(crate::heads::mot::from_entry(entry, kv)?)),
        "affordance" => Ok(Box::new(
            crate::heads::affordance::AffordanceHead::from_entry(entry, kv)?,
        )),
        "progress" => Ok(Box::new(crate::heads::progress::ProgressHead::from_entry(
            entry, kv,
        )?)),
        k => Err(HeadBuildError::UnknownKind {
            name: entry.name.clone(),
            kind: k.to_string(),
            known: KINDS.join(", "),
        }),
    }
}
