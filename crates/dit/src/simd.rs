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
