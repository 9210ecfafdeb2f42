//! The interface every docked head implements, and its types. The heads themselves live in
//! `heads/`, their one construction path in `construct.rs`, the table of kinds in `registry.rs`.

use models::fusion::DockedViewError;
use shm_types::{KvCacheView, KvDtype, KvShape, OutputStatus};

/// What a head reports about one output besides its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadOutcome {
    pub status: OutputStatus,
    /// Bytes of shared-memory KV the head read.
    pub kv_bytes_read: u64,
}

/// A head failed on one frame (the process logs it, flags the output and goes on).
#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    /// The head was asked for a docking of its own (`dock_at = "hub"`) and has none.
    #[error("a {kind} head docks in its own process only")]
    DocksInOwnProcess { kind: &'static str },
    /// The docked view it was given does not fit it.
    #[error(transparent)]
    DockedView(#[from] DockedViewError),
    /// The KV header names a source the head does not know.
    #[error("unknown KV source {0} in the KV header")]
    UnknownKvSource(u32),
    /// A head's own failure (for heads outside this crate), with its cause.
    #[error(transparent)]
    Other(Box<dyn std::error::Error + Send + Sync>),
}

/// A head docked on the hub's KV cache. `Send`: the serve loop runs `forward` on a thread of
/// rayon's pool (`kernels::on_pool`), so that the head's own parallel splits are cheap forks.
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

    /// Whether it reads a cache of `dtype` (`pipeline.kv_dtype`). Every built-in head reads
    /// both; a head that answers `false` is refused at docking with a message naming both dtypes.
    fn reads(&self, dtype: KvDtype) -> bool {
        let _ = dtype;
        true
    }

    /// Whether it computes from the model's cache (the default): such a head answers a cache of
    /// the hub's `synthetic` source (`kv_source = 0`, an integrity pattern, not a model's K and V)
    /// with `input_rejected` unless its table says `accept_synthetic = true`. The `checksum`
    /// head reads either.
    fn needs_model_kv(&self) -> bool {
        true
    }

    /// Reads one frame's KV in place and fills `out` (`output_len()` values, in shared memory).
    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError>;

    /// Heads whose docking can run beside the hub (`dock_at = "hub"`): the shape of their docked
    /// view, a cache of `L_a` layers of `[S_v, D'_a]` K̃ and Ṽ with no context section. `None`
    /// (the default): the head docks in its own process only.
    fn docked_shape(&self) -> Option<KvShape> {
        None
    }

    /// The docking alone (the dock process's half): writes the fused K̃ and Ṽ of `kv` into
    /// `docked` in the layout of [`DockedHead::docked_shape`].
    fn dock(&mut self, kv: &KvCacheView<'_>, docked: &mut [f32]) -> Result<(), HeadError> {
        let _ = (kv, docked);
        Err(HeadError::DocksInOwnProcess { kind: self.kind() })
    }

    /// The rest of [`DockedHead::forward`] from a docked view (the head's half): the same
    /// output, bit for bit, as `forward` on the cache the view was docked from.
    fn forward_docked(
        &mut self,
        docked: &KvCacheView<'_>,
        out: &mut [f32],
    ) -> Result<HeadOutcome, HeadError> {
        let _ = (docked, out);
        Err(HeadError::DocksInOwnProcess { kind: self.kind() })
    }
}

/// A head with `dock_at = "hub"` as its process serves it: it reads the docked view (its
/// [`DockedHead::docked_shape`], f32) and runs [`DockedHead::forward_docked`].
pub struct DockedAtHub<'h> {
    pub head: &'h mut dyn DockedHead,
    pub shape: KvShape,
}

impl DockedHead for DockedAtHub<'_> {
    fn kind(&self) -> &'static str {
        self.head.kind()
    }

    fn expected_kv(&self) -> &KvShape {
        &self.shape
    }

    fn output_shape(&self) -> &[u32] {
        self.head.output_shape()
    }

    fn reads(&self, dtype: KvDtype) -> bool {
        dtype == KvDtype::F32
    }

    fn needs_model_kv(&self) -> bool {
        self.head.needs_model_kv()
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        self.head.forward_docked(kv, out)
    }
}

/// Loading a head's model (its weights, dock and statistics) for a hub failed.
#[derive(Debug, thiserror::Error)]
pub enum HeadLoadError {
    /// A tensor is missing, of the wrong shape or of an unsupported dtype (the error names the
    /// tensor, the file and both shapes).
    #[error(transparent)]
    Weights(#[from] checkpoint::WeightError),
    /// The docking interface does not fit the hub (the error names both widths).
    #[error(transparent)]
    Dock(#[from] models::fusion::full::DockBuildError),
    /// The head's table disagrees with itself or with the hub (the message names the key).
    #[error("{0}")]
    Table(String),
    /// The dataset statistics file cannot be read or does not fit the head.
    #[error("{0}")]
    Stats(String),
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
    /// The table does not parse or its weights file cannot be opened.
    #[error("heads.{name}: {message}")]
    Config { name: String, message: String },
    /// The head's model could not be loaded for this hub.
    #[error("heads.{name}: {source}")]
    Load {
        name: String,
        #[source]
        source: Box<HeadLoadError>,
    },
}

/// The `dock_at = "hub"` half of [`DockedHead`] for a head whose network docks through
/// [`models::fusion::SplitDocking`] (the field `$net`, e.g. `expert` or `net.fused`):
/// `docked_shape`, `dock` (the dock process fuses and writes the docked view) and
/// `forward_docked` (the head reads the view back into its network's fused buffers and runs
/// `$rest(self, seq, out)`, the part of its `forward` after the fuse). Used inside the head's
/// `impl DockedHead`.
#[macro_export]
macro_rules! docks_at_hub {
    ($($net:ident).+, $rest:expr) => {
        fn docked_shape(&self) -> Option<shm_types::KvShape> {
            Some(models::fusion::SplitDocking::docked_shape(&self.$($net).+))
        }

        fn dock(
            &mut self,
            kv: &shm_types::KvCacheView<'_>,
            docked: &mut [f32],
        ) -> Result<(), $crate::head::HeadError> {
            models::fusion::SplitDocking::fuse_docked(&mut self.$($net).+, kv, docked);
            Ok(())
        }

        fn forward_docked(
            &mut self,
            docked: &shm_types::KvCacheView<'_>,
            out: &mut [f32],
        ) -> Result<$crate::head::HeadOutcome, $crate::head::HeadError> {
            models::fusion::SplitDocking::read_docked(&mut self.$($net).+, docked)?;
            let rest: fn(&mut Self, u64, &mut [f32]) = $rest;
            rest(self, docked.header.seq, out);
            Ok($crate::head::HeadOutcome {
                status: shm_types::OutputStatus::Ok,
                kv_bytes_read: docked.kv_bytes(),
            })
        }
    };
}

impl From<models::expert::ExpertLoadError> for HeadLoadError {
    fn from(e: models::expert::ExpertLoadError) -> Self {
        use models::expert::ExpertLoadError as E;
        match e {
            E::Weights(e) => Self::Weights(e),
            E::Dock(e) => Self::Dock(e),
            E::Mismatch(message) => Self::Table(message),
        }
    }
}

impl From<models::affordance::SmallLoadError> for HeadLoadError {
    fn from(e: models::affordance::SmallLoadError) -> Self {
        use models::affordance::SmallLoadError as E;
        match e {
            E::Weights(e) => Self::Weights(e),
            E::Dock(e) => Self::Dock(e),
        }
    }
}
