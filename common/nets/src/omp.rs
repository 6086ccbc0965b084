//! libtorch's OpenMP thread pool for our own loops (the fused Adam step, the octree conv backward).
//! Between operators libtorch's OpenMP workers spin, waiting for the next parallel region; a
//! second pool of ours would compete with them for the same cores. So the loops enter the
//! same pool, through `GOMP_parallel` (what `#pragma omp parallel` compiles to), looked up in
//! the process at run time. Without it (another OpenMP runtime), they run on the caller alone.

use std::ffi::{c_int, c_uint, c_void};
use std::sync::OnceLock;

type Body = extern "C" fn(*mut c_void);
type Parallel = unsafe extern "C" fn(Body, *mut c_void, c_uint, c_uint);
type Query = unsafe extern "C" fn() -> c_int;

struct Omp {
    parallel: Parallel,
    thread_num: Query,
    num_threads: Query,
}

fn omp() -> Option<&'static Omp> {
    static OMP: OnceLock<Option<Omp>> = OnceLock::new();
    OMP.get_or_init(|| {
        let find = |name: &std::ffi::CStr| {
            // SAFETY: dlsym with a NUL-terminated name; a null result is handled.
            let p = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
            (!p.is_null()).then_some(p)
        };
        let (p, t, n) = (
            find(c"GOMP_parallel")?,
            find(c"omp_get_thread_num")?,
            find(c"omp_get_num_threads")?,
        );
        // SAFETY: libgomp's documented signatures for these three entry points.
        unsafe {
            Some(Omp {
                parallel: std::mem::transmute::<*mut c_void, Parallel>(p),
                thread_num: std::mem::transmute::<*mut c_void, Query>(t),
                num_threads: std::mem::transmute::<*mut c_void, Query>(n),
            })
        }
    })
    .as_ref()
}

/// Runs `body(thread, threads)` on up to `threads` threads of libtorch's pool, the caller
/// being thread 0, and returns when all are done; `body(0, 1)` without a pool.
pub fn parallel<F: Fn(usize, usize) + Sync>(threads: usize, body: F) {
    let Some(omp) = omp().filter(|_| threads > 1) else {
        return body(0, 1);
    };
    extern "C" fn run<F: Fn(usize, usize) + Sync>(data: *mut c_void) {
        // SAFETY: `data` points at the `(body, omp)` pair below, alive until GOMP_parallel returns.
        let (body, omp) = unsafe { &*(data as *const (&F, &Omp)) };
        let (t, n) = unsafe { ((omp.thread_num)(), (omp.num_threads)()) };
        body(t.max(0) as usize, n.max(1) as usize);
    }
    let data = (&body, omp);
    // SAFETY: `run::<F>` matches GOMP_parallel's callback type; `body` is Sync, so sharing it
    // between the team's threads is sound; flags 0 is the default.
    unsafe {
        (omp.parallel)(
            run::<F>,
            &data as *const (&F, &Omp) as *mut c_void,
            threads as c_uint,
            0,
        )
    };
}

/// The part `[lo, hi)` of `0..n` that thread `t` of `threads` takes.
pub fn share(n: usize, t: usize, threads: usize) -> (usize, usize) {
    let chunk = n.div_ceil(threads);
    ((t * chunk).min(n), ((t + 1) * chunk).min(n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_element_is_visited_once() {
        let _ = tch::get_num_threads(); // libtorch (and its OpenMP runtime) loaded
        let n = 10_001;
        let hits: Vec<AtomicUsize> = (0..n).map(|_| AtomicUsize::new(0)).collect();
        parallel(2, |t, threads| {
            let (lo, hi) = share(n, t, threads);
            hits[lo..hi].iter().for_each(|h| {
                h.fetch_add(1, Ordering::Relaxed);
            });
        });
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
        assert!(omp().is_some(), "libtorch's GOMP_parallel not found");
    }
}
