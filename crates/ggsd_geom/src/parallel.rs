//! The one place the crate touches threads.
//!
//! All data parallelism goes through [`install`], which runs a closure inside a rayon pool owned by
//! this crate. Two lessons from `tokenizers`:
//!
//! * `GGSD_NUM_THREADS` sets the pool size (`1` runs everything on one pool thread; unset or `0`
//!   uses rayon's default, one thread per core).
//! * A process forked after the pool started (PyTorch `DataLoader` workers) inherits the pool's
//!   bookkeeping but not its threads; using it would deadlock. The pool records the pid that made
//!   it, and a forked child builds a fresh pool of its own instead.
//!
//! Results never depend on the thread count: every parallel routine splits work into chunks of a
//! fixed size and combines them in chunk order.

use std::sync::{Arc, Mutex, PoisonError};

use rayon::{ThreadPool, ThreadPoolBuilder};

/// Work items per parallel chunk. Fixed (not derived from the thread count) so that chunked
/// reductions combine in the same order on every machine.
pub const CHUNK: usize = 4096;

struct Pool {
    pid: u32,
    threads: usize,
    workers: Arc<ThreadPool>,
}

static POOL: Mutex<Option<Pool>> = Mutex::new(None);

/// Threads requested through `GGSD_NUM_THREADS` (0 = rayon's default).
#[must_use]
pub fn requested_threads() -> usize {
    std::env::var("GGSD_NUM_THREADS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .unwrap_or(0)
}

fn pool() -> Option<Arc<ThreadPool>> {
    let pid = std::process::id();
    let threads = requested_threads();
    let mut guard = POOL.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(existing) = guard.as_ref() {
        if existing.pid == pid && existing.threads == threads {
            return Some(Arc::clone(&existing.workers));
        }
        if existing.pid != pid {
            // Forked child: the parent's worker threads do not exist here. Never drop that
            // pool (dropping signals threads that are gone); leak it and build our own.
            if let Some(stale) = guard.take() {
                std::mem::forget(stale);
            }
        }
        // Same process, `GGSD_NUM_THREADS` changed: the old pool is replaced below and
        // dropped once the calls still running in it return.
    }
    let built = ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("ggsd-geom-{i}"))
        .build()
        .ok()?;
    let built = Arc::new(built);
    *guard = Some(Pool {
        pid,
        threads,
        workers: Arc::clone(&built),
    });
    Some(built)
}

/// Runs `work` inside the crate's thread pool (so its `par_iter`s use that pool, never
/// rayon's global one), sized by `GGSD_NUM_THREADS` as it is at this call. If no pool can be
/// built, runs it on the calling thread.
pub fn install<R: Send>(work: impl FnOnce() -> R + Send) -> R {
    match pool() {
        Some(pool) => pool.install(work),
        None => work(),
    }
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    #[test]
    fn install_runs_parallel_iterators() {
        let total: u64 = super::install(|| (0..10_000u64).into_par_iter().sum());
        assert_eq!(total, 10_000 * 9_999 / 2);
    }
}
