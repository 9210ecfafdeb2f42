//! What the action experts share (Faster-WAM's action expert, [`crate::action`], and Fast-WAM's
//! MoT expert, [`crate::mot`]): their sizes and sampler settings, the error of loading one, and
//! the sizes a checkpoint's tensor shapes give.

use crate::fusion::DockBuildError;
use checkpoint::{Checkpoint, WeightError};

/// An action expert's sizes and its sampler (docs/design.md §5.3, §7: the keys of its table).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub num_layers: usize,
    pub action_dim: usize,
    /// Actions per chunk.
    pub horizon: usize,
    pub freq_dim: usize,
    pub eps: f64,
    /// Euler steps of the sampler.
    pub steps: usize,
    /// The schedule's shift.
    pub shift: f64,
}

impl ExpertConfig {
    /// The attention's width, `num_heads · head_dim`.
    pub fn width(&self) -> usize {
        self.num_heads * self.head_dim
    }

    /// Every size at least 1 and `head_dim` even (RoPE pairs): an error names the key.
    pub fn check(&self) -> Result<(), String> {
        let keys = [
            ("dim", self.dim),
            ("ffn_dim", self.ffn_dim),
            ("num_heads", self.num_heads),
            ("head_dim", self.head_dim),
            ("num_layers", self.num_layers),
            ("action_dim", self.action_dim),
            ("horizon", self.horizon),
            ("freq_dim", self.freq_dim),
            ("steps", self.steps),
        ];
        if let Some((k, v)) = keys.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{k} = {v}: must be at least 1"));
        }
        if !self.head_dim.is_multiple_of(2) {
            return Err(format!(
                "head_dim = {}: must be even (RoPE pairs)",
                self.head_dim
            ));
        }
        Ok(())
    }
}

/// Loading an action expert for a hub failed.
#[derive(Debug, thiserror::Error)]
pub enum ExpertLoadError {
    /// A tensor is missing, of the wrong shape or of an unsupported dtype (the error names the
    /// tensor, the file and both shapes).
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The docking does not fit the hub (the error names both widths).
    #[error(transparent)]
    Dock(#[from] DockBuildError),
    /// The expert's sizes or options disagree with each other, the checkpoint or the hub (the
    /// message names the key and both sides).
    #[error("{0}")]
    Mismatch(String),
}

/// The action expert's sizes as its tensors' shapes give them (docs/design.md §13): `dim` and
/// `action_dim` from `action_encoder.weight [dim, action_dim]`, `ffn_dim` from
/// `blocks.0.ffn.0.weight`, `freq_dim` from `time_embedding.0.weight`, `num_layers` from the
/// `blocks.N`, and the attention's width from `blocks.0.self_attn.q.weight`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExpertDims {
    pub dim: usize,
    pub ffn_dim: usize,
    pub action_dim: usize,
    pub freq_dim: usize,
    pub num_layers: usize,
    /// num_heads · head_dim.
    pub width: usize,
}

impl ExpertDims {
    /// The sizes of the action expert in `c` (its ActionDiT names after `prefix`: `""`, or a
    /// Faster-WAM checkpoint's `mot.mixtures.action.`), or an error naming the tensor that is
    /// missing or of too few axes.
    pub fn of(c: &Checkpoint, prefix: &str) -> Result<Self, String> {
        let axis = |name: &str, i: usize| -> Result<usize, String> {
            let name = format!("{prefix}{name}");
            let name = name.as_str();
            let shape = c.shape(name).ok_or_else(|| {
                format!(
                    "{}: no tensor {name:?} to take the action head's dims from",
                    c.describe_sources()
                )
            })?;
            shape.get(i).copied().ok_or_else(|| {
                format!(
                    "{}: tensor {name:?} has shape {shape:?}, no axis {i}",
                    c.describe_sources()
                )
            })
        };
        let num_layers =
            checkpoint::published::count_blocks(c, prefix).map_err(|e| e.to_string())?;
        Ok(Self {
            dim: axis("action_encoder.weight", 0)?,
            action_dim: axis("action_encoder.weight", 1)?,
            ffn_dim: axis("blocks.0.ffn.0.weight", 0)?,
            freq_dim: axis("time_embedding.0.weight", 1)?,
            num_layers,
            width: axis("blocks.0.self_attn.q.weight", 0)?,
        })
    }
}
