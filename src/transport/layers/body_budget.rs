//! The request-byte budget: reward-RPC request bodies hold their bytes from one server-wide
//! [`FairPool`] (`--max-inflight-request-bytes`) until the request ends.
//!
//! A message's bytes are taken all at once when its 5-byte gRPC header (flag, big-endian
//! length) arrives, when the whole message fits the budget: taken piece by piece as they
//! arrive, concurrent messages could each hold part of the budget and all be refused, none
//! able to finish. A body that does not fit now is refused with RESOURCE_EXHAUSTED; a tenant
//! over its fair share of the bytes is refused before one within it. With the request slots of
//! [`super::admission`], this bounds the memory that request messages can take. A body that
//! fails (the caller reset the stream mid-message) is noted on the request's ticket.
//!
//! A reward RPC's body must also keep coming: a gap of more than `--header-timeout` between its
//! frames before it ends (a message announced and never finished, or never ended) fails the
//! request with DEADLINE_EXCEEDED (`MESSAGE_STALLED`), counted in
//! `reward_stalled_requests_total`, so it gives back its request slot and bytes then instead of
//! at `--request-timeout`.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use http::Request;
use http_body::Frame;
use tokio::time::Sleep;
use tonic::body::Body;
use tonic::{Code, Status};

use super::admission::pool_refusal;
use super::{Check, RecentLatency, Ticket, ticket_of};
use crate::error::{Pool, status_for};
use crate::tenancy::fair_pool::FairPool;
use crate::tenancy::{Caller, Tenant};

/// The body-budget check, for a [`super::CheckLayer`]: wraps each request's body.
#[derive(Debug, Clone)]
pub(crate) struct BodyBudget {
    bytes: FairPool,
    recent: Arc<RecentLatency>,
    /// Longest gap between a reward RPC's body frames (`--header-timeout`).
    stall_after: Duration,
}

impl BodyBudget {
    /// At most `max_bytes` of request bodies held at once, the last `fair_reserve` of them for
    /// tenants within their share; a reward RPC's body may pause at most `stall_after`.
    pub(crate) fn new(
        max_bytes: u64,
        fair_reserve: f64,
        recent: Arc<RecentLatency>,
        stall_after: Duration,
    ) -> Self {
        Self {
            bytes: FairPool::new(max_bytes, fair_reserve),
            recent,
            stall_after,
        }
    }
}

impl Check for BodyBudget {
    fn check(&self, request: &mut Request<Body>) -> Result<(), Status> {
        let ticket = ticket_of(request);
        // Only admitted reward RPCs have a caller; other bodies are watched, not charged.
        let budget = request
            .extensions()
            .get::<Caller>()
            .map(|caller| (self.bytes.clone(), caller.tenant.clone()));
        let recent = self.recent.clone();
        let body = std::mem::replace(request.body_mut(), Body::empty());
        *request.body_mut() = Body::new(Watched {
            inner: body,
            ticket,
            budget,
            recent,
            reserved: 0,
            header_seen: false,
            header: Vec::with_capacity(5),
            charged: 0,
            stall_after: self.stall_after,
            stall: None,
            stall_armed: false,
        });
        Ok(())
    }
}

/// A request body that takes its bytes from the budget, and notes when it fails.
struct Watched {
    inner: Body,
    ticket: Arc<Ticket>,
    /// The budget and the tenant charged, for reward RPCs; `None` counts nothing.
    budget: Option<(FairPool, Tenant)>,
    /// When a refusal should be retried.
    recent: Arc<RecentLatency>,
    /// Bytes taken for the message being received that have not arrived yet.
    reserved: u64,
    /// Whether the message header has been read whole.
    header_seen: bool,
    /// The message header's bytes gathered so far (at most 5).
    header: Vec<u8>,
    /// Bytes that arrived before the header was whole (not yet taken).
    charged: u64,
    /// Longest gap between frames of a reward RPC's body.
    stall_after: Duration,
    /// The gap's timer: made at the first wait, reset at each later one.
    stall: Option<Pin<Box<Sleep>>>,
    /// The timer was set for the wait in progress.
    stall_armed: bool,
}

impl Watched {
    /// Whether the body has waited longer than `stall_after` for its next frame (reward RPCs
    /// only: their bodies are one message, sent at once).
    fn stalled(&mut self, cx: &mut Context<'_>) -> bool {
        if self.budget.is_none() {
            return false;
        }
        if !std::mem::replace(&mut self.stall_armed, true) {
            let deadline = tokio::time::Instant::now() + self.stall_after;
            match &mut self.stall {
                Some(timer) => timer.as_mut().reset(deadline),
                None => self.stall = Some(Box::pin(tokio::time::sleep_until(deadline))),
            }
        }
        let timer = self.stall.as_mut().expect("armed above");
        timer.as_mut().poll(cx).is_ready()
    }

    /// Bytes to take from the budget for a data frame of `n` bytes starting with `data`.
    ///
    /// The 5-byte message header may be split across frames (several streams share a
    /// connection's flow-control window, so a first frame can be tiny): its bytes are gathered,
    /// free (at most 4 bytes a stream), until all 5 are in, and then the whole message is taken
    /// at once. Charging those few bytes early would make a pool that is otherwise empty look
    /// busy, and refuse a large message an empty pool admits. Bytes beyond what a header
    /// announced (a length over the budget, which the message-size limit then refuses) are
    /// taken as they come.
    fn bytes_to_take(&mut self, data: &[u8], limit: u64) -> u64 {
        let n = data.len() as u64;
        if !self.header_seen {
            let need = 5 - self.header.len();
            self.header.extend_from_slice(&data[..need.min(data.len())]);
            if self.header.len() < 5 {
                self.charged += n;
                return 0;
            }
            self.header_seen = true;
            let h = &self.header;
            let length = u32::from_be_bytes([h[1], h[2], h[3], h[4]]);
            let whole = 5 + u64::from(length);
            let already = self.charged;
            if whole <= limit && whole >= already + n {
                self.reserved = whole - already - n;
                return whole;
            }
            // No whole-message reservation: the bytes that came free are taken now.
            return n + already;
        }
        let covered = n.min(self.reserved);
        self.reserved -= covered;
        n - covered
    }
}

impl http_body::Body for Watched {
    type Data = bytes::Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if polled.is_pending() {
            if self.stalled(cx) {
                self.stall_armed = false;
                metrics::counter!("reward_stalled_requests_total").increment(1);
                return Poll::Ready(Some(Err(status_for(
                    Code::DeadlineExceeded,
                    "MESSAGE_STALLED",
                    format!(
                        "the request body stopped arriving for {} ms before it ended (--header-timeout)",
                        self.stall_after.as_millis()
                    ),
                    &[("flag", "--header-timeout".into())],
                ))));
            }
            return polled;
        }
        self.stall_armed = false;
        match &polled {
            Poll::Ready(Some(Err(_))) => self.ticket.mark_body_broken(),
            Poll::Ready(Some(Ok(frame))) => {
                if let (Some(data), Some((budget, tenant))) =
                    (frame.data_ref(), self.budget.clone())
                {
                    let limit = budget.capacity();
                    let take = self.bytes_to_take(data, limit);
                    match budget.try_acquire(tenant.key(), tenant.weight(), None, take) {
                        Ok(permit) => self.ticket.hold_more(permit),
                        Err(refusal) => {
                            return Poll::Ready(Some(Err(pool_refusal(
                                Pool::RequestBytes,
                                limit,
                                &tenant,
                                refusal,
                                self.recent.retry_after(),
                            ))));
                        }
                    }
                }
            }
            _ => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn watched() -> Watched {
        Watched {
            inner: Body::empty(),
            ticket: Arc::default(),
            budget: None,
            recent: Arc::default(),
            reserved: 0,
            header_seen: false,
            header: Vec::new(),
            charged: 0,
            stall_after: Duration::from_secs(10),
            stall: None,
            stall_armed: false,
        }
    }

    /// A gRPC message frame: flag, big-endian length, then the first `sent` bytes.
    fn message(length: u32, sent: usize) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend(length.to_be_bytes());
        m.resize(5 + sent, 7);
        m
    }

    #[test]
    fn a_message_is_taken_whole_when_its_header_arrives() {
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&message(1000, 100), 4096), 1005);
        assert_eq!(w.bytes_to_take(&[0; 600], 4096), 0, "already taken");
        assert_eq!(w.bytes_to_take(&[0; 300], 4096), 0);
        assert_eq!(
            w.bytes_to_take(&[0; 50], 4096),
            50,
            "beyond the header's length"
        );
    }

    #[test]
    fn without_a_usable_header_bytes_are_taken_as_they_come() {
        // Over the budget: the message-size limit refuses it; count what arrives.
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&message(10_000, 100), 4096), 105);
        assert_eq!(w.bytes_to_take(&[0; 100], 4096), 100);
        // A header split across frames whose message is shorter than what arrives.
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&[0, 0, 0], 4096), 0);
        assert_eq!(w.bytes_to_take(&[0; 10], 4096), 13);
    }

    #[test]
    fn a_header_split_across_frames_still_takes_the_whole_message_at_once() {
        let mut w = watched();
        let m = message(1000, 100);
        assert_eq!(
            w.bytes_to_take(&m[..2], 4096),
            0,
            "free until the header is whole"
        );
        assert_eq!(w.bytes_to_take(&m[2..4], 4096), 0);
        // The fifth byte completes the header: the whole 1005 bytes at once.
        assert_eq!(w.bytes_to_take(&m[4..], 4096), 1005);
        assert_eq!(w.bytes_to_take(&[0; 900], 4096), 0, "already taken");
    }
}
