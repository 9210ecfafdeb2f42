//! The portable int8 kernel, the AVX2 kernel's steps in plain Rust: per block, each row's
//! products with the strip's 16 outputs summed in i32 pair by pair, then scaled by the two
//! blocks' scales and added in f32, block after block.

use super::{Group, PackedQ8, QuantRows, PAIRS, ROW_GROUP, STRIP};

/// The group's sums into `sums[i][j]` (row `rows.start + i`, output `cols.start + j`).
pub(super) fn group(
    xq: &QuantRows,
    w: &PackedQ8,
    group: &Group,
    sums: &mut [[f32; STRIP]; ROW_GROUP],
) {
    let (wq, wd) = w.strip(group.cols.start / STRIP);
    let (xs, xd) = xq.group(group.rows.start / ROW_GROUP);
    let rows = group.rows.len();
    for b in group.blocks.clone() {
        let mut dots = [[0i32; STRIP]; ROW_GROUP];
        for p in b * PAIRS..(b + 1) * PAIRS {
            let wp = &wq[p * 2 * STRIP..(p + 1) * 2 * STRIP];
            let step = &xs[p * 2 * ROW_GROUP..(p + 1) * 2 * ROW_GROUP];
            for (dots, x) in dots.iter_mut().zip(step.chunks_exact(2)).take(rows) {
                let (x0, x1) = (i32::from(x[0]), i32::from(x[1]));
                for (dot, w) in dots.iter_mut().zip(wp.chunks_exact(2)) {
                    *dot += x0 * i32::from(w[0]) + x1 * i32::from(w[1]);
                }
            }
        }
        let wd = &wd[b * STRIP..(b + 1) * STRIP];
        for (i, (sums, dots)) in sums.iter_mut().zip(&dots).enumerate().take(rows) {
            let dx = xd[b * ROW_GROUP + i];
            for ((sum, &dot), &dw) in sums.iter_mut().zip(dots).zip(wd) {
                *sum += dot as f32 * (dw * dx);
            }
        }
    }
}
