//! Where a lone caller's time goes: the server's own stage metrics around the 1-caller window.
//!
//! A lone caller should pay almost nothing over a plain batch-1 `Session::run`, since the batcher
//! never waits for company it does not expect. To see what it does pay, the benchmark reads the
//! server's `/metrics` just before and just after the 1-caller window and divides each stage's
//! histogram sum by its count: the mean wait for a request slot, image preprocessing, time in the
//! vision queue and the vision run (a batch of one), inside the server's whole-request time. What
//! the server's request time does not cover (the gRPC client, loopback, HTTP/2 framing, tokio's
//! scheduling) is the caller's mean call time minus the server's. Means, not medians: stages add
//! up only as means.
//!
//! Every call pays the round trip of the gRPC stack itself, whatever the server does. A lone
//! caller's `Health/Check` right after the window measures that floor, so the table says what
//! the reward path adds above it, and how close to a raw batch-1 run any gRPC server could come.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use serde::Serialize;

/// One scrape of `/metrics`: every series (`name{labels}`) and its value.
pub struct Scrape(HashMap<String, f64>);

/// Reads the server's `/metrics` at `addr` (host:port).
pub fn scrape(addr: &str) -> anyhow::Result<Scrape> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )?;
    let mut text = String::new();
    s.read_to_string(&mut text)?;
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b)
        .ok_or_else(|| anyhow::anyhow!("no HTTP body from {addr}/metrics"))?;
    let series = body
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (key, value) = l.rsplit_once(' ')?;
            Some((key.to_string(), value.trim().parse().ok()?))
        })
        .collect();
    Ok(Scrape(series))
}

impl Scrape {
    /// The sum over series of `name` whose labels contain `needle` (all with "").
    pub fn total(&self, name: &str, needle: &str) -> f64 {
        self.0
            .iter()
            .filter(|(k, _)| {
                let (n, labels) = k.split_once('{').unwrap_or((k, ""));
                n == name && labels.contains(needle)
            })
            .map(|(_, v)| v)
            .sum()
    }

    /// Mean of histogram `name` (seconds) between `before` and this scrape, in ms.
    fn mean_ms_since(&self, before: &Scrape, name: &str, needle: &str) -> f64 {
        let sum = |s: &Scrape| s.total(&format!("{name}_sum"), needle);
        let count = |s: &Scrape| s.total(&format!("{name}_count"), needle);
        let n = count(self) - count(before);
        if n <= 0.0 {
            return 0.0;
        }
        1e3 * (sum(self) - sum(before)) / n
    }
}

/// A lone caller's mean call, stage by stage, in ms.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stages {
    /// A plain batch-1 `Session::run` in the benchmark's own process on the provider the server
    /// serves on (the device's session with `--device`), for comparison.
    pub raw_batch1_ms: f64,
    /// The call as the caller sees it.
    pub call_ms: f64,
    /// The server's whole-request time (`reward_request_duration_seconds`, Similarity).
    pub server_ms: f64,
    /// Waiting for a request slot (`reward_admission_wait_seconds`).
    pub admission_ms: f64,
    /// Preprocessing the frame (`reward_preprocess_duration_seconds`).
    pub preprocess_ms: f64,
    /// Waiting in the vision queue (`reward_queue_time_seconds`).
    pub queue_ms: f64,
    /// The vision run, a batch of one (`reward_inference_duration_seconds`).
    pub inference_ms: f64,
    /// A lone caller's `Health/Check` round trip through the same stack: the floor every call
    /// pays, right after the window.
    pub floor_ms: f64,
}

impl Stages {
    /// The stages between two scrapes around a 1-caller window whose caller made calls of
    /// `call_ms` on average, beside a raw batch-1 run of `raw_batch1_ms` and a no-work call of
    /// `floor_ms`.
    pub fn between(
        before: &Scrape,
        after: &Scrape,
        call_ms: f64,
        raw_batch1_ms: f64,
        floor_ms: f64,
    ) -> Self {
        Self {
            floor_ms,
            raw_batch1_ms,
            call_ms,
            server_ms: after.mean_ms_since(
                before,
                "reward_request_duration_seconds",
                "rpc=\"Similarity\"",
            ),
            admission_ms: after.mean_ms_since(before, "reward_admission_wait_seconds", ""),
            preprocess_ms: after.mean_ms_since(before, "reward_preprocess_duration_seconds", ""),
            queue_ms: after.mean_ms_since(before, "reward_queue_time_seconds", "tower=\"vision\""),
            inference_ms: after.mean_ms_since(
                before,
                "reward_inference_duration_seconds",
                "tower=\"vision\"",
            ),
        }
    }

    /// The median of each stage over rounds.
    pub fn median(rounds: &[Stages]) -> Stages {
        let m = |f: fn(&Stages) -> f64| super::loadgen::median(rounds.iter().map(f).collect());
        Stages {
            raw_batch1_ms: m(|s| s.raw_batch1_ms),
            call_ms: m(|s| s.call_ms),
            server_ms: m(|s| s.server_ms),
            admission_ms: m(|s| s.admission_ms),
            preprocess_ms: m(|s| s.preprocess_ms),
            queue_ms: m(|s| s.queue_ms),
            inference_ms: m(|s| s.inference_ms),
            floor_ms: m(|s| s.floor_ms),
        }
    }

    /// The table of stages.
    pub fn render(&self) -> String {
        let inside = self.admission_ms + self.preprocess_ms + self.queue_ms + self.inference_ms;
        let rows = [
            (
                "raw vision batch 1 (Session::run on the same provider, this process)",
                self.raw_batch1_ms,
            ),
            ("server: waiting for a request slot", self.admission_ms),
            ("server: preprocessing the frame", self.preprocess_ms),
            ("server: in the vision queue", self.queue_ms),
            ("server: the vision run (a batch of one)", self.inference_ms),
            (
                "server: the rest (decode pool hops if pooled, text cache, answer)",
                self.server_ms - inside,
            ),
            (
                "outside the server (gRPC client, loopback, HTTP/2)",
                self.call_ms - self.server_ms,
            ),
            ("the call, as the caller sees it", self.call_ms),
            (
                "the call minus raw batch 1",
                self.call_ms - self.raw_batch1_ms,
            ),
            (
                "a call that runs no model (Health/Check), as the caller sees it",
                self.floor_ms,
            ),
            (
                "the call minus raw batch 1 minus that floor",
                self.call_ms - self.raw_batch1_ms - self.floor_ms,
            ),
        ];
        let mut out = String::from(
            "\nthe lone caller's mean call, stage by stage (means per call from the server's metrics, medians over rounds):\n\n| stage | ms |\n|---|---:|\n",
        );
        for (name, ms) in rows {
            out += &format!("| {name} | {ms:.3} |\n");
        }
        out += &format!(
            "\nover that floor a lone caller can reach at most {:.3} of raw batch-1 throughput\n",
            self.ceiling()
        );
        out
    }

    /// The most of raw batch-1 throughput a caller can reach who pays the gRPC floor and nothing
    /// else: raw / (raw + floor).
    pub fn ceiling(&self) -> f64 {
        self.raw_batch1_ms / (self.raw_batch1_ms + self.floor_ms)
    }
}
