//! Rotary position embedding, interleaved (docs/design.md §4): channels (2r, 2r+1) of each head form one
//! complex number multiplied by `e^{i·p·ω_r}`; undoing multiplies by the conjugate.
//!
//! - 1D, head_dim D: `ω_r = θ^(−2r/D)`.
//! - 3D: d_h = d_w = D div 3 (even), d_t = D − 2·d_h; the first d_t/2 pairs rotate with the frame
//!   index t at `θ^(−2r/d_t)`, the next d_h/2 with the row h at `θ^(−2r/d_h)`, the last d_w/2 with
//!   the column w at `θ^(−2r/d_w)` (r restarts at 0 in each group). Every head uses the same table.
//! - Per head ([`RopeTable::per_head`]): each head of a row at angles of its own (the released
//!   Faster-WAM's `lifted_3d` action positions).

/// The 3D split is defined beside the KV fingerprint (the hub's RoPE layout is part of it).
pub use kv_format::{rope3d_split, RopeSplitError};

/// cos and sin of every (row, pair) angle.
#[derive(Debug, Clone)]
pub struct RopeTable {
    cos: Vec<f32>,
    sin: Vec<f32>,
    rows: usize,
    /// Pairs of one table row: head_dim / 2, or heads · head_dim / 2 for a per-head table.
    pairs: usize,
    /// Heads one table row covers: 1 (the row applies to every head) or all of them.
    row_heads: usize,
}

impl RopeTable {
    fn from_angles(rows: usize, pairs: usize, angle: impl Fn(usize, usize) -> f64) -> Self {
        let mut cos = Vec::with_capacity(rows * pairs);
        let mut sin = Vec::with_capacity(rows * pairs);
        for r in 0..rows {
            for p in 0..pairs {
                let a = angle(r, p);
                cos.push(a.cos() as f32);
                sin.push(a.sin() as f32);
            }
        }
        Self {
            cos,
            sin,
            rows,
            pairs,
            row_heads: 1,
        }
    }

    /// A table whose every head has angles of its own: `angle(row, head, pair)` for pairs
    /// `0..head_dim / 2`. Applied to rows of exactly `heads` heads.
    pub fn per_head(
        rows: usize,
        heads: usize,
        head_dim: usize,
        angle: impl Fn(usize, usize, usize) -> f64,
    ) -> Self {
        let pairs = head_dim / 2;
        let mut table = Self::from_angles(rows, heads * pairs, |row, p| {
            angle(row, p / pairs, p % pairs)
        });
        table.row_heads = heads;
        table
    }

    /// 1D RoPE at `positions` (one row each).
    pub fn rope_1d(positions: &[f64], head_dim: usize, theta: f64) -> Self {
        let pairs = head_dim / 2;
        Self::from_angles(positions.len(), pairs, |row, r| {
            positions[row] * theta.powf(-2.0 * r as f64 / head_dim as f64)
        })
    }

    /// 3D RoPE over a token grid (f, h, w) in (f, h, w) row-major token order.
    pub fn rope_3d(grid: [usize; 3], head_dim: usize, theta: f64) -> Result<Self, RopeSplitError> {
        let [d_t, d_h, d_w] = rope3d_split(head_dim as u32)?.map(|d| d as usize);
        let (pt, ph) = (d_t / 2, d_h / 2);
        let [_, gh, gw] = grid;
        let rows = grid.iter().product();
        Ok(Self::from_angles(rows, head_dim / 2, |tok, r| {
            let (t, h, w) = (tok / (gh * gw), (tok / gw) % gh, tok % gw);
            if r < pt {
                t as f64 * theta.powf(-2.0 * r as f64 / d_t as f64)
            } else if r < pt + ph {
                h as f64 * theta.powf(-2.0 * (r - pt) as f64 / d_h as f64)
            } else {
                w as f64 * theta.powf(-2.0 * (r - pt - ph) as f64 / d_w as f64)
            }
        }))
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Rotates `x [rows, heads·head_dim]` in place by `e^{iθ}` (`conj`: by `e^{−iθ}`).
    fn rotate(&self, x: &mut [f32], heads: usize, conj: bool) {
        assert!(
            self.row_heads == 1 || self.row_heads == heads,
            "a per-head RoPE table of {} heads applied to rows of {heads}",
            self.row_heads
        );
        let width = heads / self.row_heads * self.pairs * 2;
        for (row, xr) in x.chunks_exact_mut(width).take(self.rows).enumerate() {
            self.rotate_row(row, xr, conj);
        }
    }

    /// Rotates one row `x [heads·head_dim]` by the angles of table row `row`.
    fn rotate_row(&self, row: usize, x: &mut [f32], conj: bool) {
        self.rotate_row_on(crate::table::table().rope, row, x, conj);
    }

    /// [`Self::rotate_row`] on one variant of the `rope` family.
    pub(crate) fn rotate_row_on(
        &self,
        variant: crate::table::Variant,
        row: usize,
        x: &mut [f32],
        conj: bool,
    ) {
        let sign = if conj { -1.0 } else { 1.0 };
        let cos = &self.cos[row * self.pairs..(row + 1) * self.pairs];
        let sin = &self.sin[row * self.pairs..(row + 1) * self.pairs];
        rotate_pairs_on(variant, x, cos, sin, sign);
    }

    /// Applies the rotation of table row `row` to one row `x [heads·head_dim]` in place (for
    /// rows handled one at a time).
    pub fn apply_row(&self, row: usize, x: &mut [f32]) {
        assert!(
            row < self.rows,
            "row {row} of a {}-row RoPE table",
            self.rows
        );
        self.rotate_row(row, x, false);
    }

    /// Undoes the rotation of table row `row` on one row `x [heads·head_dim]` in place (for
    /// rows that do not lie back to back).
    pub fn undo_row(&self, row: usize, x: &mut [f32]) {
        assert!(
            row < self.rows,
            "row {row} of a {}-row RoPE table",
            self.rows
        );
        self.rotate_row(row, x, true);
    }

    /// The undo of table row `row` over a row of `width` values (`heads·head_dim`) as two
    /// factors per value: `undo(x)[c] = x[c]·cos[c] + x[c ^ 1]·sin[c]` (each pair's cosine on
    /// both of its values, its sine with + on the first and − on the second). For kernels that
    /// undo the rotation while the values are in registers ([`crate::mix`]).
    pub fn undo_factors(&self, row: usize, width: usize, cos: &mut [f32], sin: &mut [f32]) {
        assert!(
            row < self.rows
                && width.is_multiple_of(2 * self.pairs)
                && cos.len() == width
                && sin.len() == width,
            "undo factors of row {row} over {width} values (table of {} rows, head_dim {})",
            self.rows,
            2 * self.pairs
        );
        let (tc, ts) = (
            &self.cos[row * self.pairs..(row + 1) * self.pairs],
            &self.sin[row * self.pairs..(row + 1) * self.pairs],
        );
        for c in 0..width {
            let p = (c / 2) % self.pairs;
            cos[c] = tc[p];
            sin[c] = if c % 2 == 0 { ts[p] } else { -ts[p] };
        }
    }

    /// [`Self::undo_factors`] of every row, each over `width` values: `[rows · width]` cosines
    /// and sines.
    pub fn undo_factor_rows(&self, width: usize) -> (Vec<f32>, Vec<f32>) {
        let (mut cos, mut sin) = (vec![0.0; self.rows * width], vec![0.0; self.rows * width]);
        for (row, (c, s)) in cos
            .chunks_exact_mut(width)
            .zip(sin.chunks_exact_mut(width))
            .enumerate()
        {
            self.undo_factors(row, width, c, s);
        }
        (cos, sin)
    }

    /// Applies the rotation in place.
    pub fn apply(&self, x: &mut [f32], heads: usize) {
        self.rotate(x, heads, false);
    }

    /// Undoes the rotation in place (multiplies by the conjugate).
    pub fn undo(&self, x: &mut [f32], heads: usize) {
        self.rotate(x, heads, true);
    }
}

crate::table::multiversion! {
    rope:
    /// Each head's adjacent pairs `(a, b)` of `x` (heads of `2·cos.len()` values) rotated by the
    /// angles whose cosines and sines are given: `(a·c − b·s, a·s + b·c)`, `s` times `sign`.
    fn rotate_pairs / rotate_pairs_on(x: &mut [f32], cos: &[f32], sin: &[f32], sign: f32) {
        for head in x.chunks_exact_mut(cos.len() * 2) {
            for ((pair, &c), &s) in head.chunks_exact_mut(2).zip(cos).zip(sin) {
                let s = sign * s;
                let (a, b) = (pair[0], pair[1]);
                pair[0] = a * c - b * s;
                pair[1] = a * s + b * c;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dot(a: &[f32], b: &[f32]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum()
    }

    fn vecs(n: usize, seed: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + 1.0) * seed).sin()).collect()
    }

    #[test]
    fn rotate_then_undo_is_identity() {
        let t = RopeTable::rope_3d([2, 3, 4], 12, 10000.0).unwrap();
        let orig = vecs(24 * 2 * 12, 0.7);
        let mut x = orig.clone();
        t.apply(&mut x, 2);
        let mut row_by_row = orig.clone();
        for (row, xr) in row_by_row.chunks_exact_mut(24).enumerate() {
            t.apply_row(row, xr);
        }
        assert_eq!(row_by_row, x);
        assert!(x.iter().zip(&orig).any(|(a, b)| (a - b).abs() > 1e-3));
        let mut by_rows = x.clone();
        t.undo(&mut x, 2);
        for (a, b) in x.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-5);
        }
        let mut by_factors = by_rows.clone();
        for (row, xr) in by_rows.chunks_exact_mut(24).enumerate() {
            t.undo_row(row, xr);
        }
        assert_eq!(by_rows, x);
        // The same undo as two factors per value.
        let (mut cos, mut sin) = (vec![0.0; 24], vec![0.0; 24]);
        for (row, xr) in by_factors.chunks_exact_mut(24).enumerate() {
            t.undo_factors(row, 24, &mut cos, &mut sin);
            let y: Vec<f32> = (0..24)
                .map(|c| xr[c] * cos[c] + xr[c ^ 1] * sin[c])
                .collect();
            xr.copy_from_slice(&y);
        }
        for (a, b) in by_factors.iter().zip(&x) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn rope_1d_logits_depend_only_on_position_difference() {
        let d = 16;
        let (q, k) = (vecs(d, 0.3), vecs(d, 0.9));
        let logit = |pq: f64, pk: f64| {
            let t = RopeTable::rope_1d(&[pq, pk], d, 10000.0);
            let mut x = [q.clone(), k.clone()].concat();
            t.apply(&mut x, 1);
            dot(&x[..d], &x[d..])
        };
        let base = logit(3.0, 7.0);
        assert!((logit(10.0, 14.0) - base).abs() < 1e-4);
        assert!((logit(-2.0, 2.0) - base).abs() < 1e-4);
        assert!((logit(3.0, 8.0) - base).abs() > 1e-3);
    }

    #[test]
    fn rope_3d_logits_depend_only_on_the_difference_per_axis() {
        let d = 12; // split 4/4/4
        let grid = [4, 4, 4];
        let t = RopeTable::rope_3d(grid, d, 10000.0).unwrap();
        let (q, k) = (vecs(d, 0.3), vecs(d, 0.9));
        let tok = |f: usize, h: usize, w: usize| (f * 4 + h) * 4 + w;
        let logit = |a: usize, b: usize| {
            let mut x = vec![0.0; 64 * d];
            x[a * d..(a + 1) * d].copy_from_slice(&q);
            x[b * d..(b + 1) * d].copy_from_slice(&k);
            t.apply(&mut x, 1);
            dot(&x[a * d..(a + 1) * d], &x[b * d..(b + 1) * d])
        };
        let base = logit(tok(0, 1, 0), tok(1, 2, 3));
        // The same offset (1, 1, 3) elsewhere gives the same logit...
        assert!((logit(tok(2, 0, 0), tok(3, 1, 3)) - base).abs() < 1e-4);
        // ...and a shift along each axis alone keeps it too.
        for (a, b) in [
            (tok(1, 1, 0), tok(2, 2, 3)),
            (tok(0, 2, 0), tok(1, 3, 3)),
            (tok(0, 0, 0), tok(1, 1, 3)),
        ] {
            assert!((logit(a, b) - base).abs() < 1e-4);
        }
        // A different offset on any one axis changes it.
        assert!((logit(tok(0, 1, 0), tok(2, 2, 3)) - base).abs() > 1e-4);
        assert!((logit(tok(0, 1, 0), tok(1, 3, 3)) - base).abs() > 1e-4);
        assert!((logit(tok(0, 1, 0), tok(1, 2, 2)) - base).abs() > 1e-4);
    }

    #[test]
    fn rope_3d_table_follows_the_split() {
        // head_dim 12: pairs 0,1 -> t at theta^(-2r/4); 2,3 -> h; 4,5 -> w.
        let t = RopeTable::rope_3d([2, 2, 3], 12, 100.0).unwrap();
        let tok = 7; // (t, h, w) = (1, 0, 1)
        let want = [1.0, 100f64.powf(-0.5), 0.0, 0.0, 1.0, 100f64.powf(-0.5)];
        for (r, a) in want.iter().enumerate() {
            assert!(
                (f64::from(t.cos[tok * 6 + r]) - a.cos()).abs() < 1e-6,
                "pair {r}"
            );
            assert!(
                (f64::from(t.sin[tok * 6 + r]) - a.sin()).abs() < 1e-6,
                "pair {r}"
            );
        }
        assert!(RopeTable::rope_3d([1, 1, 1], 64, 10000.0).is_err());
    }
}
