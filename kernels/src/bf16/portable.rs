//! The portable bf16 kernel: the sums of the SIMD kernels over the same packed layout, one value
//! at a time.

use super::{
    acc_tile, from_bf16, x_tile, PackedBf16, Part, BLOCK, K_CHUNK, K_STEP, TILE, TILE_ROWS,
};

/// The portable kernel: the same sums, one value at a time.
///
/// # Safety
/// As for [`blocks_product`](super::blocks_product).
pub(super) unsafe fn blocks(
    xb: &[u16],
    rows: usize,
    row_tiles: usize,
    w: &PackedBf16,
    acc: *mut f32,
    part: &Part,
) {
    let steps = w.k_pad / K_STEP;
    for c in 0..w.chunks() {
        let (k0, kc) = (c * K_CHUNK, w.chunk_len(c));
        for nb in part.blocks.clone() {
            let region = &w.buf[w.region_start(c, nb)..][..kc * BLOCK];
            for r in part.rows(rows) {
                let mut sums = [0.0f32; BLOCK];
                for s in 0..kc / K_STEP {
                    let at =
                        x_tile(r / TILE_ROWS, k0 / K_STEP + s, steps) + (r % TILE_ROWS) * K_STEP;
                    let xr = &xb[at..at + K_STEP];
                    let group = &region[s * 2 * TILE..(s + 1) * 2 * TILE];
                    for pair in 0..K_STEP / 2 {
                        let (x0, x1) = (from_bf16(xr[2 * pair]), from_bf16(xr[2 * pair + 1]));
                        for (f, sum) in sums.iter_mut().enumerate() {
                            let at = (f / TILE_ROWS) * TILE + pair * 32 + (f % TILE_ROWS) * 2;
                            *sum += x0 * from_bf16(group[at]) + x1 * from_bf16(group[at + 1]);
                        }
                    }
                }
                for (t, half) in sums.chunks_exact(16).enumerate() {
                    let at = acc_tile(nb, r / TILE_ROWS, t, row_tiles) + (r % TILE_ROWS) * 16;
                    // SAFETY: the tile row lies inside acc and is this thread's alone (caller).
                    let dst = unsafe { std::slice::from_raw_parts_mut(acc.add(at), 16) };
                    if c == 0 {
                        dst.copy_from_slice(half);
                    } else {
                        dst.iter_mut().zip(half).for_each(|(d, s)| *d += s);
                    }
                }
            }
        }
    }
}
