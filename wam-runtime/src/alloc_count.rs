//! A global allocator that counts: what the no-allocation-per-frame tests of the hub and the
//! heads install in their test binaries (`#[global_allocator] static A: CountingAllocator =
//! CountingAllocator::new();`) to prove that a hot path allocates nothing on any thread.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

/// The system allocator, counting every allocation (`alloc`, `alloc_zeroed`, `realloc`).
pub struct CountingAllocator {
    allocations: AtomicU64,
}

impl CountingAllocator {
    pub const fn new() -> Self {
        Self {
            allocations: AtomicU64::new(0),
        }
    }

    /// Allocations so far, by every thread.
    pub fn allocations(&self) -> u64 {
        self.allocations.load(Ordering::Relaxed)
    }

    /// Panics unless this allocator is the one in use and counts: a test calls it first, so
    /// that a count of 0 afterwards means nothing was allocated.
    pub fn assert_counts(&self) {
        let before = self.allocations();
        drop(std::hint::black_box(vec![0u8; 16]));
        assert!(
            self.allocations() > before,
            "the counting allocator counts nothing: is it the #[global_allocator]?"
        );
    }

    fn count(&self) {
        self.allocations.fetch_add(1, Ordering::Relaxed);
    }
}

impl Default for CountingAllocator {
    fn default() -> Self {
        Self::new()
    }
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is a relaxed
// atomic, which allocates nothing.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        self.count();
        // SAFETY: the caller's contract is System's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        self.count();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        self.count();
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
