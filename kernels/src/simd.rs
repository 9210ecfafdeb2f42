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

/// The lanes of 8 f32 below `n` (all of them from 8 on), as the mask of `_mm256_maskload_ps` and
/// `_mm256_maskstore_ps`: the AVX2 kernels' partial rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) fn lanes_below(n: usize) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), lane)
}

/// Clears the upper halves of the ymm registers (after AVX code, before SSE code).
///
/// # Safety
/// The CPU has AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn zero_upper() {
    std::arch::x86_64::_mm256_zeroupper();
}

/// Bytes of a transparent huge page (x86-64 and aarch64 Linux with 4 KiB base pages).
const HUGE_PAGE: usize = 2 << 20;

/// `len` zeroed values (f32 by default) that start on a cache line, and, from 1 MiB on, on transparent huge
/// pages where the kernel grants them (Linux, `madvise(MADV_HUGEPAGE)` before the first touch).
///
/// Why: the weights, the docking's mixed matrices and the packed attention keys are streamed from
/// memory every frame or step, and on this VM (nested paging makes every TLB miss a long walk) a
/// streaming read of 86 MB ran at 19.7 GB/s on huge pages against 12.3 GB/s on 4 KiB pages
/// (measured side by side). A `Vec<f32>` only guarantees 4-byte alignment and gets
/// whatever pages malloc has.
pub struct HugePageBuf<T: Plain = f32> {
    ptr: std::ptr::NonNull<T>,
    len: usize,
    layout: std::alloc::Layout,
}

/// Element types a [`HugePageBuf`] holds: plain numbers for which all-zero bytes are a value.
///
/// # Safety
/// The all-zero bit pattern must be a valid `Self`, and `Self` must have no drop glue.
pub unsafe trait Plain: Copy + Send + Sync + 'static {}
// SAFETY: all-zero bytes are the f32 0.0; f32 is Copy.
unsafe impl Plain for f32 {}
// SAFETY: all-zero bytes are the u16 0 (bf16 +0.0); u16 is Copy.
unsafe impl Plain for u16 {}

// SAFETY: the buffer owns its allocation exclusively, like a `Vec<T>`; T is Send and Sync.
unsafe impl<T: Plain> Send for HugePageBuf<T> {}
// SAFETY: as above: shared access only reads through `&[T]`.
unsafe impl<T: Plain> Sync for HugePageBuf<T> {}

impl<T: Plain> HugePageBuf<T> {
    pub fn zeros(len: usize) -> Self {
        let bytes = len
            .checked_mul(std::mem::size_of::<T>())
            .expect("buffer size overflows usize");
        // From half a huge page on, rounded up to whole ones (a 1.5 MB per-head weight of the
        // docking takes one page: a third more memory, every access on one TLB entry).
        let align = if bytes >= HUGE_PAGE / 2 {
            HUGE_PAGE
        } else {
            64
        };
        let size = bytes.next_multiple_of(align);
        let align = align.max(std::mem::align_of::<T>());
        let layout = std::alloc::Layout::from_size_align(size, align)
            .expect("a multiple of a power-of-two alignment is a valid layout");
        if size == 0 {
            return Self {
                ptr: std::ptr::NonNull::dangling(),
                len: 0,
                layout,
            };
        }
        // SAFETY: the layout's size is not zero (checked just above).
        let raw = unsafe { std::alloc::alloc(layout) };
        if raw.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        #[cfg(target_os = "linux")]
        if align == HUGE_PAGE {
            // SAFETY: `raw` points at `size` bytes this buffer owns, 2 MiB aligned; the advice
            // changes how their pages are backed, never their contents. A refusal (a kernel
            // without THP) leaves 4 KiB pages, so the result is ignored.
            let _ = unsafe { libc::madvise(raw.cast(), size, libc::MADV_HUGEPAGE) };
        }
        // SAFETY: `raw` is valid for `size` bytes; zeroing them is the pages' first touch (after
        // the advice, so that the kernel can back them with huge pages), and all-zero bytes are
        // a valid T (`Plain`).
        unsafe { std::ptr::write_bytes(raw, 0, size) };
        Self {
            // SAFETY: `raw` is not null (checked above).
            ptr: unsafe { std::ptr::NonNull::new_unchecked(raw.cast()) },
            len,
            layout,
        }
    }

    /// A buffer holding a copy of `values`.
    pub fn from_slice(values: &[T]) -> Self {
        let mut b = Self::zeros(values.len());
        b.copy_from_slice(values);
        b
    }
}

impl<T: Plain> Drop for HugePageBuf<T> {
    fn drop(&mut self) {
        if self.layout.size() != 0 {
            // SAFETY: allocated in `zeros` with this layout, and freed only here.
            unsafe { std::alloc::dealloc(self.ptr.as_ptr().cast(), self.layout) };
        }
    }
}

impl<T: Plain> Clone for HugePageBuf<T> {
    fn clone(&self) -> Self {
        Self::from_slice(self)
    }
}

impl<T: Plain> std::fmt::Debug for HugePageBuf<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "HugePageBuf({} x {}, {}-byte aligned)",
            self.len,
            std::any::type_name::<T>(),
            self.layout.align()
        )
    }
}

impl<T: Plain> std::ops::Deref for HugePageBuf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: `ptr` points at `len` initialized T (zeroed in `zeros`) owned by `self`, or
        // is dangling with `len` 0, which a slice allows.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }
}

impl<T: Plain> std::ops::DerefMut for HugePageBuf<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`, and `&mut self` makes the access exclusive.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }
}

#[cfg(test)]
mod tests {
    use super::HugePageBuf;

    #[test]
    fn zeroed_aligned_and_owned() {
        for len in [0, 1, 17, 1000, (2 << 20) / 4, 3 << 20] {
            let mut a = HugePageBuf::<f32>::zeros(len);
            assert_eq!(a.len(), len);
            assert!(a.iter().all(|&v| v == 0.0));
            if len > 0 {
                assert_eq!(a.as_ptr() as usize % 64, 0);
                if len * 4 >= 1 << 20 {
                    assert_eq!(a.as_ptr() as usize % (2 << 20), 0);
                }
                a[len - 1] = 1.0;
                let b = a.clone();
                assert_eq!(b[len - 1], 1.0);
                assert_ne!(b.as_ptr(), a.as_ptr());
            }
        }
    }
}
