//! The docked view: the fused K̃ and Ṽ a dock process (`dock_at = "hub"`) publishes for its
//! head on `<ns>/heads/NAME/docked`, a cache of `L_a` layers of `[S_v, D'_a]` in f32 with no
//! context section, and how a head writes and reads it.

use kv_format::{KvCache, KvDtype, KvPart, KvShape};

/// A docked view does not fit the head that reads it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DockedViewError {
    /// A docked view is f32; this one holds another dtype.
    #[error("a docked view is f32, this one is {0}")]
    Dtype(KvDtype),
    /// The view holds another number of values than the head fuses.
    #[error("a docked view of {values} values, the head fuses {fused} per K and V")]
    Size { values: usize, fused: usize },
}

/// The docked view's shape of a docking into `layers` fused layers of `heads × head_dim` on
/// `hub`'s token grid (no context section, no RoPE layout left to undo).
pub fn docked_shape_of(hub: &KvShape, layers: usize, heads: u32, head_dim: u32) -> KvShape {
    KvShape {
        num_layers: layers as u32,
        grid: hub.grid,
        num_heads: heads,
        head_dim,
        rope_split: [0; 3],
        rope_theta: hub.rope_theta,
        context_rows: 0,
        text_dim: 0,
        raw_keys: false,
    }
}

/// Writes the fused `[L_a, S_v, D'_a]` K and V into `docked`, a payload of `shape`'s layout.
pub fn write_docked(shape: &KvShape, fused_k: &[f32], fused_v: &[f32], docked: &mut [f32]) {
    let layout = shape.layout();
    let section = layout.section_len();
    for j in 0..layout.num_layers {
        let rows = j * section..(j + 1) * section;
        docked[layout.section(j, KvPart::K)].copy_from_slice(&fused_k[rows.clone()]);
        docked[layout.section(j, KvPart::V)].copy_from_slice(&fused_v[rows]);
    }
}

/// Reads a docked view back into `fused_k`, `fused_v`. The view is f32 (its process checked
/// the shape when it docked).
pub fn read_docked(
    docked: &KvCache<'_>,
    fused_k: &mut [f32],
    fused_v: &mut [f32],
) -> Result<(), DockedViewError> {
    let kv_format::KvValues::F32(values) = docked.values() else {
        return Err(DockedViewError::Dtype(docked.dtype()));
    };
    let layout = docked.layout;
    let section = layout.section_len();
    if layout.num_layers * section != fused_k.len() || values.len() < layout.total_len() {
        return Err(DockedViewError::Size {
            values: values.len(),
            fused: fused_k.len(),
        });
    }
    for j in 0..layout.num_layers {
        let rows = j * section..(j + 1) * section;
        fused_k[rows.clone()].copy_from_slice(&values[layout.section(j, KvPart::K)]);
        fused_v[rows].copy_from_slice(&values[layout.section(j, KvPart::V)]);
    }
    Ok(())
}
