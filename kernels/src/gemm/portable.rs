//! The portable micro-kernel of the packed f32 product: the sums of the SIMD kernels in plain
//! loops.

use super::{Start, Tile, MAX_ROWS, PANEL};

impl Tile<'_> {
    /// The same sums in plain loops (CPUs without AVX2, and the test of the kernels).
    ///
    /// # Safety
    /// As [`Tile::run`].
    #[inline(always)]
    pub(super) unsafe fn portable(&self, rows: usize) {
        let mut acc = [[0.0f32; PANEL]; MAX_ROWS];
        for (i, a) in acc.iter_mut().enumerate().take(rows) {
            for (j, v) in a.iter_mut().enumerate().take(self.cols) {
                *v = match self.start {
                    Start::Bias(b) => b.map_or(0.0, |b| b[j]),
                    // SAFETY: inside the tile (caller's guarantee).
                    Start::Accumulate => unsafe { *self.out.add(i * self.out_stride + j) },
                };
            }
        }
        for kk in 0..self.kc {
            let wk = &self.w[kk * PANEL..(kk + 1) * PANEL];
            for (i, a) in acc.iter_mut().enumerate().take(rows) {
                let xv = if self.x_stride == 0 {
                    self.x[kk * rows + i]
                } else {
                    self.x[i * self.x_stride + kk]
                };
                for (v, &wv) in a.iter_mut().zip(wk) {
                    *v += xv * wv;
                }
            }
        }
        for (i, a) in acc.iter().enumerate().take(rows) {
            for (j, &v) in a.iter().enumerate().take(self.cols) {
                // SAFETY: inside the tile (caller's guarantee).
                unsafe { *self.out.add(i * self.out_stride + j) = v };
            }
        }
    }
}
