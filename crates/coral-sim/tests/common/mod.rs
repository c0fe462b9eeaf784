//! A counting global allocator for the no-allocation tests: each test binary
//! that uses it installs it with
//! `#[global_allocator] static GLOBAL: common::Counting = common::Counting;`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

pub struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

/// Allocations and reallocations made so far in this process.
pub fn allocations() -> usize {
    ALLOCS.load(Ordering::Relaxed)
}

/// The fewest allocations any of `runs` calls of `f` made. The counter is
/// process-wide, and the test harness's own thread now and then allocates
/// while a test runs (seen on a loaded machine: 4 in one window of 1000
/// scans, none in the next); code under test that allocates per call does
/// so in every run.
#[allow(dead_code)] // each test binary compiles this module; the per-step ones do not call it
pub fn fewest_allocations(runs: usize, mut f: impl FnMut()) -> usize {
    (0..runs)
        .map(|_| {
            let before = allocations();
            f();
            allocations() - before
        })
        .min()
        .expect("at least one run")
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
