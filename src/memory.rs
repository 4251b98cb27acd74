//! Handing freed heap memory back to the kernel, so a long-running server's resident memory
//! stays flat.
//!
//! glibc's allocator keeps what the server frees in its per-thread arenas and returns it to the
//! kernel only from the top of each heap. A server whose requests allocate and free tensors,
//! protobuf messages and PNG buffers on many threads (tokio's workers, the decode pool, ONNX
//! Runtime's) leaves free pages scattered below the top, so its resident memory creeps up for
//! hours although the live heap does not grow: a 10-minute soak grew by 2-3% after warm-up, and
//! one `malloc_trim(0)` at its end gave back about 10 MiB. The server calls `malloc_trim` every
//! `--memory-trim-interval`, off the async runtime.
//!
//! Trimming gives back whole free pages; what it cannot give back is pages partly in use, and
//! large blocks carved out of the heaps leave many of those. glibc maps a block of its own for
//! anything over its mmap threshold and unmaps it on free, but by default it raises that
//! threshold to the largest block freed so far, so after the first batch tensor (1.5 MiB on
//! snake-clip, 19 MiB on ViT-B/32) every later one comes from the heaps. Half-hour soaks side by
//! side crept up 1.3 MiB every 10 minutes with glibc's threshold and 0.3-0.6 MiB with it fixed
//! at 128 KiB, at about the same request rate. (The vision tower also keeps its batch buffer
//! between runs, so the largest block is not allocated per batch at all.)
//!
//! A mapping of its own costs a page fault for every 4 KiB page on first touch, though: at
//! 128 KiB every 224 px image tensor (602 KB) was mapped, zeroed and unmapped per image, which
//! made preprocessing a 64 x 64 frame to 224 px 4-5x slower and cut a 224 px model's throughput
//! at 64 callers by 34-47%. So the threshold is fixed at 4 MiB (`--malloc-mmap-threshold`):
//! 224 px tensors and decoded frames up to about 1280 x 720 (2.8 MB) stay on the heap, and batch
//! tensors and huge decodes get their own mappings. Elsewhere than on glibc neither does anything.

use std::time::Duration;

use crate::error::StartupError;

/// The largest mmap threshold glibc takes on 64-bit targets (its `DEFAULT_MMAP_THRESHOLD_MAX`).
pub const MAX_MMAP_THRESHOLD: usize = 32 << 20;

/// Fixes glibc's mmap threshold at `bytes`, which also stops glibc from raising it.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub(crate) fn fix_mmap_threshold(bytes: usize) -> Result<(), StartupError> {
    if bytes > MAX_MMAP_THRESHOLD {
        return Err(StartupError::Serve(format!(
            "--malloc-mmap-threshold {bytes}: glibc takes at most {MAX_MMAP_THRESHOLD} bytes (32 MiB)"
        )));
    }
    let value = libc::c_int::try_from(bytes).unwrap_or(libc::c_int::MAX);
    // SAFETY: mallopt only sets the allocator's parameters, under its own lock.
    match unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, value) } {
        1 => {
            tracing::debug!(
                bytes,
                "allocator: blocks from the mmap threshold up get their own mapping"
            );
            Ok(())
        }
        _ => Err(StartupError::Serve(format!(
            "--malloc-mmap-threshold {bytes}: the allocator refused it"
        ))),
    }
}

/// Fixes glibc's mmap threshold at `bytes` (nothing to do elsewhere than on glibc).
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub(crate) fn fix_mmap_threshold(_bytes: usize) -> Result<(), StartupError> {
    Ok(())
}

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
