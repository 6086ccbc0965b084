//! glibc malloc settings for processes that allocate and free large blocks all the time
//! (libtorch's tensors in the learner; frames, requests and 1 MiB batches in the replay
//! service): freed memory stays in the heap for the next allocation.
//!
//! By default glibc serves blocks above its mmap threshold (128 KB, growing to at most 32 MB)
//! with `mmap` and unmaps them on `free`, and trims the heap's top when it frees, so the same
//! memory is page-faulted in again and again: 300k+ minor faults per `learner bench` run, and a
//! fault costs microseconds on a virtual machine. With mmap off and trimming off, the heaps grow
//! to the working set once and are reused; resident memory stays at its peak instead of
//! shrinking. (Arenas stay per thread: one shared arena made the multi-threaded replay service
//! twice as slow.)

/// Applies the settings; a no-op outside glibc. Call at start-up, before other threads run.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called at start-up, before
    // other threads allocate.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
