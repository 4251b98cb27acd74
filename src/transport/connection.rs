//! Accepted connections with deadlines: a connection must say hello in time and may not sit idle.
//!
//! HTTP/2 has no timeout for a client that connects and never sends its preface, or that
//! dribbles a request's headers byte by byte (slow-loris); each such connection holds a file
//! descriptor and a task forever. So every accepted socket is wrapped in [`Watched`]:
//! - it must deliver the 24-byte HTTP/2 preface within `--handshake-timeout`;
//! - it is closed after `--idle-timeout` with no request in flight. The request layer marks
//!   requests in and out through the [`ConnectionState`] it finds in each request's extensions,
//!   so one with a slow request in flight never counts as idle;
//! - a request's HEADERS must complete within `--header-timeout`: the plaintext stream (after
//!   TLS) is scanned frame by frame ([`FrameScanner`]), and a HEADERS frame without END_HEADERS
//!   whose CONTINUATION frames do not end it in time closes the connection (reason `header`),
//!   where it would otherwise hold the connection for the whole idle timeout.
//!
//! A closed connection is an I/O error to hyper, which drops it; requests in flight on other
//! connections are untouched.
//!
//! [`incoming`] is the accept loop: it backs off on accept errors (out of file descriptors)
//! instead of spinning, and with TLS it runs each handshake in its own task under the handshake
//! timeout, so a slow handshake never holds up the next connection.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::Stream;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Sleep;
use tokio_rustls::server::TlsStream;
use tonic::transport::server::Connected;

use crate::transport::tls::Tls;

/// Bytes of the HTTP/2 client preface (`PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n`).
const PREFACE_LEN: u64 = 24;

/// The deadlines of every connection.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Longest a new connection may take to send the HTTP/2 preface.
    pub handshake_timeout: Duration,
    /// Longest a connection may stay open with no request in flight.
    pub idle_timeout: Duration,
    /// Longest a request's HEADERS (with their CONTINUATION frames) may take to complete.
    pub header_timeout: Duration,
}

/// What the request layer and the socket share about one connection.
#[derive(Debug)]
pub(crate) struct ConnectionState {
    opened: Instant,
    /// Requests in flight on this connection.
    active: AtomicUsize,
    /// When the last request ended, in milliseconds since `opened`.
    last_done_ms: AtomicU64,
    /// When a HEADERS frame began that has not ended yet, in milliseconds since `opened`, plus
    /// one (0: none open).
    headers_open_ms: AtomicU64,
    /// Where the plaintext stream's frames stand.
    frames: std::sync::Mutex<FrameScanner>,
}

/// Follows the HTTP/2 frames a client sends, just enough to see HEADERS start and end.
#[derive(Debug)]
pub(crate) struct FrameScanner {
    /// Bytes of the connection preface still to skip.
    preface_left: u64,
    /// The frame header being read.
    head: [u8; 9],
    head_have: usize,
    /// Bytes of the current frame's payload still to skip.
    payload_left: u64,
}

impl Default for FrameScanner {
    fn default() -> Self {
        Self {
            preface_left: PREFACE_LEN,
            head: [0; 9],
            head_have: 0,
            payload_left: 0,
        }
    }
}

/// HTTP/2 frame types and the END_HEADERS flag (RFC 9113, section 6).
const HEADERS: u8 = 0x1;
const CONTINUATION: u8 = 0x9;
const END_HEADERS: u8 = 0x4;

impl FrameScanner {
    /// Reads `data`; returns `Some(true)` when a header block opened, `Some(false)` when one
    /// closed (the last such event in `data`), `None` when neither happened.
    fn feed(&mut self, mut data: &[u8]) -> Option<bool> {
        let mut event = None;
        while !data.is_empty() {
            if self.preface_left > 0 || self.payload_left > 0 {
                let skip = if self.preface_left > 0 {
                    &mut self.preface_left
                } else {
                    &mut self.payload_left
                };
                let n = (*skip).min(data.len() as u64);
                *skip -= n;
                data = &data[n as usize..];
                continue;
            }
            let n = (9 - self.head_have).min(data.len());
            self.head[self.head_have..self.head_have + n].copy_from_slice(&data[..n]);
            self.head_have += n;
            data = &data[n..];
            if self.head_have < 9 {
                break;
            }
            self.head_have = 0;
            let [l0, l1, l2, kind, flags, ..] = self.head;
            self.payload_left = u64::from(u32::from_be_bytes([0, l0, l1, l2]));
            let ends = flags & END_HEADERS != 0;
            match kind {
                HEADERS => event = Some(!ends),
                CONTINUATION if ends => event = Some(false),
                _ => {}
            }
        }
        event
    }
}

impl ConnectionState {
    /// Marks a request in flight until the guard is dropped.
    pub(crate) fn enter(self: &Arc<Self>) -> ActiveGuard {
        self.active.fetch_add(1, Ordering::SeqCst);
        ActiveGuard(self.clone())
    }

    /// Notes plaintext bytes the client sent (after TLS), for the header deadline.
    fn scan(&self, data: &[u8]) {
        let event = self
            .frames
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .feed(data);
        match event {
            Some(true) => {
                let ms = self.opened.elapsed().as_millis() as u64 + 1;
                self.headers_open_ms.store(ms, Ordering::SeqCst);
            }
            Some(false) => self.headers_open_ms.store(0, Ordering::SeqCst),
            None => {}
        }
    }

    /// How long a header block has been open, if one is.
    fn headers_open_for(&self) -> Option<Duration> {
        match self.headers_open_ms.load(Ordering::SeqCst) {
            0 => None,
            ms => Some(
                self.opened
                    .elapsed()
                    .saturating_sub(Duration::from_millis(ms - 1)),
            ),
        }
    }

    /// How long the connection has had nothing in flight, if nothing is in flight.
    fn idle_for(&self) -> Option<Duration> {
        if self.active.load(Ordering::SeqCst) > 0 {
            return None;
        }
        let since_open = self.opened.elapsed();
        let last = Duration::from_millis(self.last_done_ms.load(Ordering::SeqCst));
        Some(since_open.saturating_sub(last))
    }
}

/// A request in flight on a connection.
pub(crate) struct ActiveGuard(Arc<ConnectionState>);

impl Drop for ActiveGuard {
    fn drop(&mut self) {
        let ms = self.0.opened.elapsed().as_millis() as u64;
        self.0.last_done_ms.store(ms, Ordering::SeqCst);
        self.0.active.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The connection info tonic puts into every request's extensions.
#[derive(Debug, Clone)]
pub(crate) struct ConnectionInfo {
    /// The connection's shared state.
    pub state: Arc<ConnectionState>,
    /// The peer's address, if the socket knows it.
    pub peer: Option<std::net::SocketAddr>,
    /// The subject common name of the verified client certificate (mutual TLS), if any.
    pub client_cn: Option<String>,
}

/// An accepted TCP connection under [`ConnectionLimits`].
pub(crate) struct Watched {
    stream: TcpStream,
    limits: ConnectionLimits,
    state: Arc<ConnectionState>,
    read: u64,
    timer: Pin<Box<Sleep>>,
}

impl Watched {
    /// Wraps an accepted stream; its handshake clock starts now.
    pub(crate) fn new(stream: TcpStream, limits: ConnectionLimits) -> Self {
        Self {
            stream,
            limits,
            state: Arc::new(ConnectionState {
                opened: Instant::now(),
                active: AtomicUsize::new(0),
                last_done_ms: AtomicU64::new(0),
                headers_open_ms: AtomicU64::new(0),
                frames: std::sync::Mutex::new(FrameScanner::default()),
            }),
            read: 0,
            timer: Box::pin(tokio::time::sleep(limits.handshake_timeout)),
        }
    }

    /// Whether a deadline has passed; re-arms the timer for the next check otherwise.
    fn expired(&mut self, cx: &mut Context<'_>) -> Option<(&'static str, &'static str)> {
        loop {
            let next = if self.read < PREFACE_LEN {
                let left = self
                    .limits
                    .handshake_timeout
                    .checked_sub(self.state.opened.elapsed());
                match left {
                    None => {
                        return Some(("handshake", "no HTTP/2 preface within --handshake-timeout"));
                    }
                    Some(left) => left,
                }
            } else {
                match self.state.idle_for() {
                    Some(idle) if idle >= self.limits.idle_timeout => {
                        return Some(("idle", "no request within --idle-timeout"));
                    }
                    Some(idle) => self.limits.idle_timeout - idle,
                    // Busy: look again after one idle period.
                    None => self.limits.idle_timeout,
                }
            };
            let next = match self.state.headers_open_for() {
                Some(open) if open >= self.limits.header_timeout => {
                    return Some((
                        "header",
                        "a request's headers did not complete within --header-timeout",
                    ));
                }
                Some(open) => next.min(self.limits.header_timeout - open),
                None => next,
            };
            let when = tokio::time::Instant::now() + next;
            self.timer.as_mut().reset(when);
            if self.timer.as_mut().poll(cx).is_pending() {
                return None;
            }
        }
    }
}

impl Connected for Watched {
    type ConnectInfo = ConnectionInfo;

    fn connect_info(&self) -> ConnectionInfo {
        ConnectionInfo {
            state: self.state.clone(),
            peer: self.stream.peer_addr().ok(),
            client_cn: None,
        }
    }
}

impl AsyncRead for Watched {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.stream).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = &polled {
            self.read += (buf.filled().len() - before) as u64;
            return polled;
        }
        match self.expired(cx) {
            Some((reason, why)) => {
                metrics::counter!("reward_connections_closed_total", "reason" => reason)
                    .increment(1);
                Poll::Ready(Err(std::io::Error::new(std::io::ErrorKind::TimedOut, why)))
            }
            None => polled,
        }
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// The subject common name of a DER certificate, if it has one.
fn common_name(der: &[u8]) -> Option<String> {
    let (_, cert) = x509_parser::parse_x509_certificate(der).ok()?;
    let cn = cert.subject().iter_common_name().next()?;
    cn.as_str().ok().map(str::to_string)
}

/// One accepted connection, plain or TLS.
pub(crate) enum Conn {
    /// Plaintext HTTP/2.
    Plain(Watched),
    /// HTTP/2 over TLS.
    Tls(Box<TlsStream<Watched>>),
}

impl Connected for Conn {
    type ConnectInfo = ConnectionInfo;

    fn connect_info(&self) -> ConnectionInfo {
        match self {
            Self::Plain(w) => w.connect_info(),
            Self::Tls(t) => {
                let (watched, session) = t.get_ref();
                let mut info = watched.connect_info();
                info.client_cn = session
                    .peer_certificates()
                    .and_then(|chain| chain.first())
                    .and_then(|cert| common_name(cert.as_ref()));
                info
            }
        }
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let (polled, state) = match self.get_mut() {
            Self::Plain(w) => (Pin::new(&mut *w).poll_read(cx, buf), w.state.clone()),
            Self::Tls(t) => {
                let state = t.get_ref().0.state.clone();
                (Pin::new(t.as_mut()).poll_read(cx, buf), state)
            }
        };
        if let Poll::Ready(Ok(())) = &polled {
            state.scan(&buf.filled()[before..]);
        }
        polled
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        match self.get_mut() {
            Self::Plain(w) => Pin::new(w).poll_write(cx, buf),
            Self::Tls(t) => Pin::new(t.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        match self.get_mut() {
            Self::Plain(w) => Pin::new(w).poll_flush(cx),
            Self::Tls(t) => Pin::new(t.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        match self.get_mut() {
            Self::Plain(w) => Pin::new(w).poll_shutdown(cx),
            Self::Tls(t) => Pin::new(t.as_mut()).poll_shutdown(cx),
        }
    }
}

/// How long accepting pauses after an error such as running out of file descriptors.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Accept errors that concern one connection only (it was reset before it was accepted).
fn is_per_connection(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(
        e.kind(),
        ConnectionAborted | ConnectionReset | ConnectionRefused | Interrupted
    )
}

/// The next connection, with `TCP_NODELAY` set. An accept error that is not about one connection
/// (out of file descriptors or memory) pauses accepting for [`ACCEPT_BACKOFF`] and is logged at
/// most once a second, instead of being retried in a hot loop.
async fn accept(listener: &TcpListener, logged: &mut Option<Instant>) -> TcpStream {
    loop {
        match listener.accept().await {
            Ok((stream, _)) => {
                // Small replies must not wait for Nagle's algorithm (40 ms stalls).
                let _ = stream.set_nodelay(true);
                return stream;
            }
            Err(e) if is_per_connection(&e) => continue,
            Err(e) => {
                metrics::counter!("reward_accept_errors_total").increment(1);
                if logged.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                    tracing::warn!(error = %e, "cannot accept connections; backing off");
                    *logged = Some(Instant::now());
                }
                tokio::time::sleep(ACCEPT_BACKOFF).await;
            }
        }
    }
}

/// Handshakes waiting for the server to take them, before new ones wait.
const HANDSHAKED_BACKLOG: usize = 256;

/// The server's incoming connections: plain, or TLS when `tls` is given.
pub(crate) fn incoming(
    listener: TcpListener,
    limits: ConnectionLimits,
    tls: Option<Arc<Tls>>,
) -> Pin<Box<dyn Stream<Item = std::io::Result<Conn>> + Send>> {
    let Some(tls) = tls else {
        return Box::pin(futures_util::stream::unfold(
            (listener, None::<Instant>),
            move |(listener, mut logged)| async move {
                let stream = accept(&listener, &mut logged).await;
                let conn = Conn::Plain(Watched::new(stream, limits));
                Some((Ok(conn), (listener, logged)))
            },
        ));
    };
    let (tx, rx) = tokio::sync::mpsc::channel::<Conn>(HANDSHAKED_BACKLOG);
    tokio::spawn(async move {
        let mut logged = None;
        loop {
            let stream = tokio::select! {
                // The server stopped taking connections: close the listener.
                () = tx.closed() => return,
                stream = accept(&listener, &mut logged) => stream,
            };
            let (tx, acceptor) = (tx.clone(), tls.acceptor());
            tokio::spawn(async move {
                let watched = Watched::new(stream, limits);
                let handshake = acceptor.accept(watched);
                match tokio::time::timeout(limits.handshake_timeout, handshake).await {
                    Ok(Ok(stream)) => {
                        let _ = tx.send(Conn::Tls(Box::new(stream))).await;
                    }
                    Ok(Err(e)) => {
                        metrics::counter!("reward_tls_handshake_failures_total").increment(1);
                        tracing::debug!(error = %e, "TLS handshake failed");
                    }
                    Err(_) => {
                        metrics::counter!("reward_connections_closed_total", "reason" => "handshake")
                            .increment(1);
                    }
                }
            });
        }
    });
    Box::pin(futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|conn| (Ok(conn), rx))
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(kind: u8, flags: u8, payload: usize) -> Vec<u8> {
        let len = (payload as u32).to_be_bytes();
        let mut f = vec![len[1], len[2], len[3], kind, flags, 0, 0, 0, 1];
        f.resize(9 + payload, 0xab);
        f
    }

    #[test]
    fn the_scanner_sees_header_blocks_open_and_close_across_reads() {
        let mut s = FrameScanner::default();
        let mut bytes = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
        bytes.extend(frame(0x4, 0, 6)); // SETTINGS
        assert_eq!(s.feed(&bytes), None);
        let open = frame(HEADERS, 0, 10);
        // Split mid-header: nothing is known until the 9 bytes are in.
        assert_eq!(s.feed(&open[..5]), None);
        assert_eq!(s.feed(&open[5..]), Some(true));
        assert_eq!(s.feed(&frame(CONTINUATION, 0, 3)), None);
        assert_eq!(s.feed(&frame(CONTINUATION, END_HEADERS, 3)), Some(false));
        // A whole header block in one frame opens nothing.
        assert_eq!(s.feed(&frame(HEADERS, END_HEADERS | 0x1, 20)), Some(false));
        // A DATA frame's payload that looks like a HEADERS frame is skipped, not parsed.
        let mut data = frame(0x0, 0, 9);
        data[9..].copy_from_slice(&frame(HEADERS, 0, 0));
        assert_eq!(s.feed(&data), None);
    }
}
