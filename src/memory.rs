//! Handing freed heap memory back to the kernel, so a long-running server's resident memory
//! stays flat.
//!
//! glibc's allocator keeps what the server frees in its per-thread arenas and returns it to the
//! kernel only from the top of each heap. A server whose requests allocate and free tensors,
//! protobuf messages and PNG buffers on many threads (tokio's workers, the decode pool, ONNX
//! Runtime's) leaves free pages scattered below the top, so its resident memory creeps up for
//! hours although the live heap does not grow: a 10-minute soak grew by 2-3% after warm-up, and
//! one `malloc_trim(0)` at its end gave back about 10 MiB. The server calls `malloc_trim` every
//! `--memory-trim-interval`, off the async runtime. Elsewhere than on glibc this does nothing.

use std::time::Duration;

/// Gives the allocator's free pages back to the kernel; whether any were.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub(crate) fn trim() -> bool {
    // SAFETY: malloc_trim takes a padding size and only walks the allocator's own arenas under
    // their locks; it is safe to call from any thread at any time.
    unsafe { libc::malloc_trim(0) == 1 }
}

/// Gives the allocator's free pages back to the kernel; whether any were (never, here).
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub(crate) fn trim() -> bool {
    false
}

/// Trims every `every` until the task is dropped, counting the trims that released memory.
pub(crate) async fn trim_every(every: Duration) {
    let mut ticks = tokio::time::interval(every);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    ticks.tick().await;
    loop {
        ticks.tick().await;
        // Walking the arenas takes a few milliseconds: not on a runtime thread.
        if let Ok(true) = tokio::task::spawn_blocking(trim).await {
            metrics::counter!("reward_memory_trims_total").increment(1);
        }
    }
}
