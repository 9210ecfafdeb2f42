//! What a head that samples an action chunk from an expert keeps around it (the action head and
//! the MoT head): the table it was built from, the dataset statistics (the output's denormalized
//! half), the output's shape and the frame's noise, sized once.

use crate::head::{DockedHead, HeadError, HeadLoadError, HeadOutcome};
use models::flow::{frame_noise, NoiseSource};
use models::fusion::SplitDocking;
use shm_types::{KvCache, KvCacheView, KvShape, OutputStatus};
use std::path::Path;
use wam_runtime::normalizer::{DatasetStats, NormMode, Normalizer};

/// The keys of a sampling head's table that the plumbing around its expert reads.
pub trait SamplingTable {
    fn horizon(&self) -> usize;
    fn action_dim(&self) -> usize;
    /// `stats`, resolved against the pipeline file.
    fn stats(&self) -> Option<&Path>;
    fn normalization(&self) -> NormMode;
    fn stepwise_action_norm(&self) -> bool;
    /// Where each frame's noise comes from (seeded per frame unless the table says otherwise).
    fn noise_source(&self) -> NoiseSource {
        NoiseSource::Seeded
    }
    fn seed(&self) -> u64;
}

/// The expert inside a [`SamplingHead`]: its head's kind, the hub it was built for and one
/// frame's chunk.
pub trait SampledExpert: Send {
    /// The config `kind` of its head.
    const KIND: &'static str;

    /// The hub's KV shape the expert was built for.
    fn hub(&self) -> &KvShape;

    /// The whole expert on one frame: reads `kv`, then samples `[H, A]` into `chunk` from `noise`.
    fn run(&mut self, kv: &KvCache<'_>, noise: &[f32], chunk: &mut [f32]);

    /// The bytes of a frame's cache that [`SampledExpert::run`] reads.
    fn bytes_read(kv: &KvCacheView<'_>) -> u64;

    /// The shape of its docked view, for an expert whose docking can run beside the hub.
    fn docked_shape(&self) -> Option<KvShape> {
        None
    }

    /// Its docking halves, for an expert whose docking can run beside the hub.
    fn split(&mut self) -> Option<&mut dyn SplitSampling> {
        None
    }
}

/// An expert whose docking runs in a process of its own: once the docked view is read back
/// ([`SplitDocking::read_docked`]), it samples from the noise alone.
pub trait SplitSampling: SplitDocking {
    /// Samples `[H, A]` into `chunk` from `noise` on the docked view read last.
    fn sample(&mut self, noise: &[f32], chunk: &mut [f32]);
}

/// An expert `E` behind its table `C`: the head's output is `[H, A]`, or `[2, H, A]` (normalized,
/// then in dataset units) with statistics. It dereferences to its expert.
pub struct SamplingHead<C, E> {
    pub cfg: C,
    pub expert: E,
    pub stats: Option<Normalizer>,
    shape: Vec<u32>,
    noise_buf: Vec<f32>,
}

impl<C, E> std::ops::Deref for SamplingHead<C, E> {
    type Target = E;

    fn deref(&self) -> &E {
        &self.expert
    }
}

impl<C, E> std::ops::DerefMut for SamplingHead<C, E> {
    fn deref_mut(&mut self) -> &mut E {
        &mut self.expert
    }
}

impl<C: SamplingTable, E> SamplingHead<C, E> {
    /// The head around `expert`, with the statistics its table names.
    pub fn new(cfg: C, expert: E) -> Result<Self, HeadLoadError> {
        let (hz, a) = (cfg.horizon(), cfg.action_dim());
        let stats = match cfg.stats() {
            None => None,
            Some(p) => Some(
                action_normalizer(p, cfg.normalization(), cfg.stepwise_action_norm(), a, hz)
                    .map_err(HeadLoadError::Stats)?,
            ),
        };
        let chunk = [hz as u32, a as u32];
        Ok(Self {
            shape: if stats.is_some() {
                [&[2][..], &chunk].concat()
            } else {
                chunk.to_vec()
            },
            stats,
            noise_buf: vec![0.0; hz * a],
            expert,
            cfg,
        })
    }

    /// The frame's noise `x_0 ~ N(0, I)` `[H, action_dim]` from the table's noise source.
    pub fn noise(&self, seq: u64, out: &mut [f32]) {
        frame_noise(self.cfg.noise_source(), self.cfg.seed(), seq, out);
    }

    /// The shape of every output.
    pub fn output_shape(&self) -> &[u32] {
        &self.shape
    }

    /// Values per output.
    pub fn output_values(&self) -> usize {
        self.shape.iter().map(|&d| d as usize).product()
    }

    /// Frame `seq`'s output: its noise, then `sample(expert, noise, chunk)` into the first
    /// `[H, A]` of `out`, then the denormalized half. Allocates nothing.
    pub fn sample_frame(
        &mut self,
        seq: u64,
        out: &mut [f32],
        sample: impl FnOnce(&mut E, &[f32], &mut [f32]),
    ) {
        let n = self.cfg.horizon() * self.cfg.action_dim();
        let mut noise = std::mem::take(&mut self.noise_buf);
        self.noise(seq, &mut noise);
        sample(&mut self.expert, &noise, &mut out[..n]);
        self.noise_buf = noise;
        denormalize_half(self.stats.as_ref(), &mut out[..self.output_values()]);
    }
}

impl<C: SamplingTable + Send, E: SampledExpert> DockedHead for SamplingHead<C, E> {
    fn kind(&self) -> &'static str {
        E::KIND
    }

    fn expected_kv(&self) -> &KvShape {
        self.expert.hub()
    }

    fn output_shape(&self) -> &[u32] {
        SamplingHead::output_shape(self)
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        self.sample_frame(kv.header.seq, out, |e, noise, chunk| {
            e.run(kv, noise, chunk)
        });
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: E::bytes_read(kv),
        })
    }

    fn docked_shape(&self) -> Option<KvShape> {
        self.expert.docked_shape()
    }

    fn dock(&mut self, kv: &KvCacheView<'_>, docked: &mut [f32]) -> Result<(), HeadError> {
        let split = self.expert.split();
        let split = split.ok_or(HeadError::DocksInOwnProcess { kind: E::KIND })?;
        split.fuse_docked(kv, docked);
        Ok(())
    }

    fn forward_docked(
        &mut self,
        docked: &KvCacheView<'_>,
        out: &mut [f32],
    ) -> Result<HeadOutcome, HeadError> {
        let split = self.expert.split();
        let split = split.ok_or(HeadError::DocksInOwnProcess { kind: E::KIND })?;
        split.read_docked(docked)?;
        self.sample_frame(docked.header.seq, out, |e, noise, chunk| {
            if let Some(split) = e.split() {
                split.sample(noise, chunk);
            }
        });
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: docked.kv_bytes(),
        })
    }
}

/// A sampling head's statistics (`stats`, `normalization`, `stepwise_action_norm`): the
/// published dataset statistics' `action` field (docs/design.md §12), global or one row per
/// horizon step.
pub fn action_normalizer(
    path: &Path,
    mode: NormMode,
    stepwise: bool,
    action_dim: usize,
    horizon: usize,
) -> Result<Normalizer, String> {
    DatasetStats::load(path)
        .and_then(|s| s.normalizer("action", mode, action_dim, stepwise.then_some(horizon)))
        .map_err(|e| e.to_string())
}

/// With statistics, the second half of `out` (`[2, H, A]`) is the first half denormalized.
pub fn denormalize_half(stats: Option<&Normalizer>, out: &mut [f32]) {
    if let Some(stats) = stats {
        let (normalized, units) = out.split_at_mut(out.len() / 2);
        stats.denormalize(normalized, units);
    }
}

/// [`SamplingTable`] for a table struct with `horizon`, `action_dim`, `stats`, `normalization`,
/// `stepwise_action_norm` and `seed` fields, and optionally the expression of its noise source.
#[macro_export]
macro_rules! sampling_table {
    ($t:ty $(, noise = |$s:ident| $noise:expr)?) => {
        impl $crate::heads::sampling::SamplingTable for $t {
            fn horizon(&self) -> usize {
                self.horizon
            }
            fn action_dim(&self) -> usize {
                self.action_dim
            }
            fn stats(&self) -> Option<&std::path::Path> {
                self.stats.as_deref()
            }
            fn normalization(&self) -> wam_runtime::normalizer::NormMode {
                self.normalization
            }
            fn stepwise_action_norm(&self) -> bool {
                self.stepwise_action_norm
            }
            $(fn noise_source(&self) -> models::flow::NoiseSource {
                let $s = self;
                $noise
            })?
            fn seed(&self) -> u64 {
                self.seed
            }
        }
    };
}
