//! The portable layer mix: the sums of the SIMD kernels in plain loops, columns in blocks of 64
//! on the stack.

use super::{Mix, MixOut};
use kv_format::dtype::{from_bf16, to_bf16, KvValues};

impl Mix<'_> {
    /// The same sums in plain loops (CPUs without AVX2, and the test of the kernels).
    #[inline(always)]
    pub(super) fn portable(&self, rows: usize, out: &mut MixOut<'_>) {
        match self.x {
            KvValues::F32(x) => self.portable_over(rows, out, |i| x[i]),
            KvValues::Bf16(x) => self.portable_over(rows, out, |i| from_bf16(x[i])),
        }
    }

    /// [`Mix::portable`] with x's value `i` read by `x`.
    #[inline(always)]
    fn portable_over(&self, rows: usize, out: &mut MixOut<'_>, x: impl Fn(usize) -> f32) {
        // Columns in blocks of 64 (even, so that a pair never straddles two): the sums live on
        // the stack, nothing is allocated per token.
        const BLOCK: usize = 64;
        let (layers, width, x_stride) = (self.layers, self.width, self.x_stride);
        for i in 0..rows {
            for c0 in (0..width).step_by(BLOCK) {
                let n = BLOCK.min(width - c0);
                let mut sums = [0.0f32; BLOCK];
                for l in 0..layers {
                    let c = self.a[i * layers + l];
                    let row = l * x_stride + c0;
                    for (j, s) in sums[..n].iter_mut().enumerate() {
                        *s += c * x(row + j);
                    }
                }
                let mut done = [0.0f32; BLOCK];
                for c in 0..n {
                    done[c] = match self.rot {
                        Some(r) => sums[c] * r.cos[c0 + c] + sums[c ^ 1] * r.sin[c0 + c],
                        None => sums[c],
                    };
                }
                let at = i * self.out_stride + c0;
                match out {
                    MixOut::F32(o) => o[at..at + n].copy_from_slice(&done[..n]),
                    MixOut::Bf16(o) => {
                        for (d, &v) in o[at..at + n].iter_mut().zip(&done[..n]) {
                            *d = to_bf16(v);
                        }
                    }
                }
            }
        }
    }
}
