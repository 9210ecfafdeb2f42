//! The AMX-BF16 kernel. Tiles: 0-3 the f32 sums of 32 rows × 32 features (two row tiles ×
//! two feature tiles), 4-5 the A tiles of x (rows 0..16 and 16..32 of the group), 6-7 the B
//! tiles of W (features 0..16 and 16..32 of the block). The tile registers keep their values
//! between `asm!` blocks (the compiler never allocates them: the AMX target features are not
//! enabled for Rust code).

use super::{acc_tile, x_tile, PackedBf16, Part, BLOCK, K_CHUNK, K_STEP, TILE, TILE_ROWS};
use std::arch::asm;

/// Row tiles of one panel: a panel's x (128 rows × a chunk, up to 1 MiB) stays in L2 while
/// every block of the part reuses it.
const PANEL_TILES: usize = 8;

/// The tile configuration: palette 1, eight tiles of 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn full() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1;
        for t in 0..8 {
            c[16 + 2 * t] = 64;
            c[48 + t] = TILE_ROWS as u8;
        }
        Self(c)
    }
}

/// # Safety
/// As for `blocks_product`; AMX is granted to this process.
pub(super) unsafe fn blocks(
    xb: &[u16],
    row_tiles: usize,
    w: &PackedBf16,
    acc: *mut f32,
    direct: Option<(super::SharedOut, usize, usize)>,
    part: &Part,
) {
    let range = &part.blocks;
    // Where the C tile (block nb, row tile rt, half t) lives, its row stride in bytes, and
    // whether it starts from what is stored there (the bias in `out`) rather than from zero.
    let c_tile = |nb: usize, rt: usize, t: usize| -> (*mut f32, usize, bool) {
        match direct {
            Some((out, stride, tiles)) if rt < tiles => (
                // SAFETY: row tile rt (< tiles, whole) of out holds 16 rows of this block's
                // 32 columns (the caller's guarantee).
                unsafe { out.0.add(rt * TILE_ROWS * stride + nb * BLOCK + t * 16) },
                stride * 4,
                true,
            ),
            // SAFETY: the tile lies inside acc (the caller's guarantee).
            _ => (
                unsafe { acc.add(acc_tile(nb, rt, t, row_tiles)) },
                64,
                false,
            ),
        }
    };
    let cfg = TileConfig::full();
    // SAFETY: the configuration is a valid palette-1 layout; the tile state is granted.
    unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
    let steps = w.k_pad / K_STEP;

    let xb = xb.as_ptr();
    for c in 0..w.chunks() {
        let (s0, kc) = (c * K_CHUNK / K_STEP, w.chunk_len(c));
        for panel in part.row_tiles.clone().step_by(PANEL_TILES) {
            let panel = panel..(panel + PANEL_TILES).min(part.row_tiles.end);
            for nb in range.clone() {
                let region = w.buf[w.region_start(c, nb)..][..kc * BLOCK].as_ptr();
                // The block after this one: the next of the range, else the first of the next
                // chunk (none after the last); its kc × 64 bytes are kc lines.
                let (next, next_lines) = if nb + 1 < range.end {
                    (w.region_start(c, nb + 1), kc)
                } else if c + 1 < w.chunks() {
                    (w.region_start(c + 1, range.start), w.chunk_len(c + 1))
                } else {
                    (0, 0)
                };
                let next = w.buf[next..].as_ptr().cast::<i8>();
                let groups = panel.len().div_ceil(2);
                let pf_per_step = next_lines.div_ceil(groups * (kc / K_STEP));
                let mut pf = 0;
                let first = c == 0;
                for rt in panel.clone().step_by(2) {
                    let two = rt + 1 < panel.end;
                    // SAFETY: rows rt·16.. of acc's block nb are this thread's (caller); the
                    // tile reads stay inside xb (row_tiles × steps tiles) and the region.
                    unsafe {
                        let (cp, cs, kept) = c_tile(nb, rt, 0);
                        let cp1 = c_tile(nb, rt, 1).0;
                        // The second row tile only where there is one.
                        let (cp2, cs2, kept2) = if two {
                            c_tile(nb, rt + 1, 0)
                        } else {
                            (cp, cs, kept)
                        };
                        let cp3 = if two { c_tile(nb, rt + 1, 1).0 } else { cp1 };
                        if first && !kept {
                            asm!("tilezero tmm0", "tilezero tmm1", options(nostack, nomem));
                        } else {
                            asm!(
                                "tileloadd tmm0, [{c0} + {cs}*1]",
                                "tileloadd tmm1, [{c1} + {cs}*1]",
                                c0 = in(reg) cp,
                                c1 = in(reg) cp1,
                                cs = in(reg) cs,
                                options(nostack, readonly)
                            );
                        }
                        if two && first && !kept2 {
                            asm!("tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
                        } else if two {
                            asm!(
                                "tileloadd tmm2, [{c0} + {cs}*1]",
                                "tileloadd tmm3, [{c1} + {cs}*1]",
                                c0 = in(reg) cp2,
                                c1 = in(reg) cp3,
                                cs = in(reg) cs2,
                                options(nostack, readonly)
                            );
                        }
                        let a = xb.add(x_tile(rt, s0, steps));
                        let a2 = xb.add(x_tile(rt + 1, s0, steps));
                        for s in 0..kc / K_STEP {
                            let b0 = region.add(s * 2 * TILE);
                            let a0 = a.add(s * TILE_ROWS * K_STEP);
                            // The next block's weights, from memory into L2, spread
                            // evenly over this block's steps (every row group's).
                            let until = (pf + pf_per_step).min(next_lines);
                            while pf < until {
                                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(
                                    next.add(pf * 64),
                                );
                                pf += 1;
                            }
                            if two {
                                // Each load just before the first product that
                                // reads it: tiles are not renamed, so a load waits
                                // for the last product that read its tile.
                                asm!(
                                    "tileloadd tmm4, [{a0} + {st}*1]",
                                    "tileloadd tmm6, [{b0} + {st}*1]",
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    "tileloadd tmm7, [{b1} + {st}*1]",
                                    "tdpbf16ps tmm1, tmm4, tmm7",
                                    "tileloadd tmm5, [{a1} + {st}*1]",
                                    "tdpbf16ps tmm2, tmm5, tmm6",
                                    "tdpbf16ps tmm3, tmm5, tmm7",
                                    a0 = in(reg) a0,
                                    a1 = in(reg) a2.add(s * TILE_ROWS * K_STEP),
                                    b0 = in(reg) b0,
                                    b1 = in(reg) b0.add(TILE),
                                    st = in(reg) 64usize,
                                    options(nostack, readonly)
                                );
                            } else {
                                asm!(
                                    "tileloadd tmm4, [{a0} + {st}*1]",
                                    "tileloadd tmm6, [{b0} + {st}*1]",
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    "tileloadd tmm7, [{b1} + {st}*1]",
                                    "tdpbf16ps tmm1, tmm4, tmm7",
                                    a0 = in(reg) a0,
                                    b0 = in(reg) b0,
                                    b1 = in(reg) b0.add(TILE),
                                    st = in(reg) 64usize,
                                    options(nostack, readonly)
                                );
                            }
                        }
                        asm!(
                            "tilestored [{c0} + {cs}*1], tmm0",
                            "tilestored [{c1} + {cs}*1], tmm1",
                            c0 = in(reg) cp,
                            c1 = in(reg) cp1,
                            cs = in(reg) cs,
                            options(nostack)
                        );
                        if two {
                            asm!(
                                "tilestored [{c0} + {cs}*1], tmm2",
                                "tilestored [{c1} + {cs}*1], tmm3",
                                c0 = in(reg) cp2,
                                c1 = in(reg) cp3,
                                cs = in(reg) cs2,
                                options(nostack)
                            );
                        }
                    }
                }
            }
        }
    }
    // SAFETY: releases the tile state this call configured.
    unsafe { asm!("tilerelease", options(nostack, nomem)) };
}
