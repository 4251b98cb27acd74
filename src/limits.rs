//! Every bound a request can make the server spend, with its default, in one place.
//!
//! The flags are read by clap straight into [`Limits`] (flattened into `reward-server`'s
//! arguments), the engine keeps it in its config and reports it in its info, and validation,
//! the batchers, the decode pool and the request layer read their bounds from it. So a default
//! is written once, here, and a new bound is one field.

use std::time::Duration;

/// `--max-batch`'s default on a CPU (a GPU gets 128 unless `--max-batch` is given).
pub const DEFAULT_MAX_BATCH: usize = 32;

/// `--max-delay`'s default, parsed by clap and by [`Limits::default`] alike.
const DEFAULT_MAX_DELAY: &str = "5ms";

/// The server's bounds, as flags.
#[derive(Debug, Clone, Copy, PartialEq, clap::Args)]
pub struct Limits {
    /// Longest a job waits for company that is already on its way, e.g. "5ms".
    #[arg(long, env = "REWARD_MAX_DELAY", default_value = DEFAULT_MAX_DELAY, value_parser = humantime::parse_duration)]
    pub max_delay: Duration,
    /// Most jobs waiting per tower; more are refused with RESOURCE_EXHAUSTED.
    #[arg(long, env = "REWARD_QUEUE_SIZE", default_value_t = 1024, value_parser = positive)]
    pub queue_size: usize,
    /// Most images in one request.
    #[arg(long, env = "REWARD_MAX_IMAGES", default_value_t = 256)]
    pub max_images_per_request: usize,
    /// Most pixels in one image (width x height).
    #[arg(long, env = "REWARD_MAX_PIXELS", default_value_t = 4096 * 4096)]
    pub max_pixels_per_image: u64,
    /// Largest request message in bytes (gRPC's usual default is 4 MiB).
    #[arg(long, env = "REWARD_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Prompts kept in the text-embedding cache (0 disables it).
    #[arg(long = "text-cache", env = "REWARD_TEXT_CACHE", default_value_t = 4096)]
    pub text_cache_size: usize,
    /// Most bytes the text-embedding cache holds, prompts and embeddings together.
    #[arg(long, env = "REWARD_TEXT_CACHE_BYTES", default_value_t = 64 << 20)]
    pub text_cache_bytes: usize,
    /// Most bytes of image preprocessing in flight server-wide (decoded pixels, resize buffers,
    /// tensors); images wait for their share, and one that could never fit is refused.
    #[arg(long, env = "REWARD_MAX_DECODE_BYTES", default_value_t = 512 << 20)]
    pub max_decode_bytes: u64,
    /// Raw frames whose preprocessing holds at most this many bytes in all (per request) are
    /// preprocessed on the async runtime instead of the decode pool, saving two thread hops a
    /// call; 0 sends every image to the pool. Encoded images always go to the pool.
    #[arg(long, env = "REWARD_INLINE_PREPROCESS_BYTES", default_value_t = 256 << 10)]
    pub inline_preprocess_bytes: u64,
    /// Most texts in one Embed request.
    #[arg(long, env = "REWARD_MAX_TEXTS", default_value_t = 256)]
    pub max_texts_per_request: usize,
    /// Most custom templates in one request.
    #[arg(long, env = "REWARD_MAX_TEMPLATES", default_value_t = 128)]
    pub max_templates: usize,
    /// Longest custom template in bytes.
    #[arg(long, env = "REWARD_MAX_TEMPLATE_BYTES", default_value_t = 1024)]
    pub max_template_bytes: usize,
    /// Most reward RPCs running at once; more wait for a slot (--max-waiting-requests), before
    /// their message is read.
    #[arg(long, env = "REWARD_MAX_CONCURRENT_REQUESTS", default_value_t = 64)]
    pub max_concurrent_requests: usize,
    /// Most reward RPCs waiting for a request slot, served in fair order as slots free; more
    /// are refused with RESOURCE_EXHAUSTED (0: refuse as soon as the slots are full).
    #[arg(long, env = "REWARD_MAX_WAITING_REQUESTS", default_value_t = 256)]
    pub max_waiting_requests: usize,
    /// Longest a reward RPC waits for a request slot before it is refused with
    /// RESOURCE_EXHAUSTED, e.g. "5s" (the caller's deadline may end it sooner).
    #[arg(long, env = "REWARD_ADMISSION_WAIT", default_value = "5s", value_parser = humantime::parse_duration)]
    pub admission_wait: Duration,
    /// Most bytes of request messages held at once, server-wide; a message that arrives while
    /// the budget is spent is refused with RESOURCE_EXHAUSTED. At least --max-message-bytes.
    #[arg(long, env = "REWARD_MAX_INFLIGHT_REQUEST_BYTES", default_value_t = 256 << 20)]
    pub max_inflight_request_bytes: u64,
    /// The part of each bounded pool (request bytes, queue slots, places to wait for a request
    /// slot; the request slots themselves when --max-waiting-requests is 0), 0 to 0.9, kept for
    /// tenants within their weighted fair share: a tenant alone uses the rest, and one over its
    /// share is refused (TENANT_OVER_SHARE) before one within it (docs/sharing.md).
    #[arg(long, env = "REWARD_FAIR_RESERVE", default_value_t = 0.25, value_parser = fraction)]
    pub fair_reserve: f64,
}

impl Default for Limits {
    /// The flags' defaults (parsed from the attributes above with no arguments and the
    /// environment ignored, so each default is written once).
    fn default() -> Self {
        use clap::{Args, FromArgMatches};
        let command = Self::augment_args(clap::Command::new("limits"))
            .mut_args(|a| a.env(None::<&'static str>));
        Self::from_arg_matches(&command.get_matches_from(["limits"]))
            .expect("every limit has a default")
    }
}

fn positive(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

fn fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(f) if (0.0..=0.9).contains(&f) => Ok(f),
        Ok(f) => Err(format!("{f} is outside 0 to 0.9")),
        Err(e) => Err(e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_come_from_the_flags_and_ignore_the_environment() {
        let l = Limits::default();
        assert_eq!(l.queue_size, 1024);
        assert_eq!(l.max_delay, Duration::from_millis(5));
        assert_eq!(l.max_concurrent_requests, 64);
        assert_eq!(l.max_message_bytes, 64 << 20);
        assert_eq!(l.fair_reserve, 0.25);
        assert_eq!(l.max_waiting_requests, 256);
        assert_eq!(l.admission_wait, Duration::from_secs(5));
    }
}
