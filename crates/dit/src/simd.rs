//! faer's AVX/AVX-512 kernels return with the upper halves of the vector registers dirty (no
//! `vzeroupper`). Every legacy-SSE instruction that runs afterwards (glibc's `expf` and `tanhf`,
//! and this crate's own scalar code compiled for baseline x86-64) then pays a state-transition
//! penalty: measured here, 2.58 M `expf` took 438 ms after one faer matmul and 8 ms after
//! `vzeroupper`. So every faer call in this crate is followed by [`clear_upper_state`].

/// Clears the upper halves of the AVX registers (`vzeroupper`) where the CPU has AVX.
#[inline]
pub fn clear_upper_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked just above), and between two calls of this
            // crate no vector register holds a live value, so zeroing their upper halves is safe.
            unsafe { zero_upper() }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn zero_upper() {
    std::arch::x86_64::_mm256_zeroupper();
}

/// `len` f32 values whose first lies on a 64-byte boundary (one cache line): for rows written
/// with aligned streaming stores ([`crate::mix`]). A `Vec<f32>` only guarantees 4-byte alignment.
#[derive(Debug, Clone)]
pub struct Aligned64 {
    buf: Vec<f32>,
    start: usize,
    len: usize,
}

impl Aligned64 {
    pub fn zeros(len: usize) -> Self {
        let buf = vec![0.0f32; len + 16];
        let start = buf.as_ptr().align_offset(64).min(15);
        Self { buf, start, len }
    }
}

impl std::ops::Deref for Aligned64 {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[self.start..self.start + self.len]
    }
}

impl std::ops::DerefMut for Aligned64 {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn aligned64_starts_on_a_cache_line() {
        for len in [0, 1, 17, 1000] {
            let mut a = super::Aligned64::zeros(len);
            assert_eq!(a.len(), len);
            assert!(a.iter().all(|&v| v == 0.0));
            if len > 0 {
                assert_eq!(a.as_ptr() as usize % 64, 0);
                a[len - 1] = 1.0;
                assert_eq!(a.clone()[len - 1], 1.0);
            }
        }
    }
}
