//! Connections the server cannot be held open by: every accepted TCP connection is wrapped in
//! a [`Conn`] that closes it when it has sent no request within the handshake timeout, when it
//! has had no open stream for the idle timeout, when the server drains and it has never opened
//! a stream, or when the drain deadline cuts it; the accept
//! loop ([`Incoming`]) refuses connections beyond the cap; and the [`TrackStreams`] layer counts
//! each connection's open streams and, once the server drains, ends every open response stream
//! (PlanStream, health Watch, reflection) with UNAVAILABLE after its current message.
//!
//! The connection and its streams meet by the peer address: [`Conn`] registers its state under
//! it in [`Connections`], the layer finds it from the request's `TcpConnectInfo` (plain or
//! under TLS), so `Request::remote_addr` keeps working for the rest of the service.
//!
//! The layer also answers an oversized message RESOURCE_EXHAUSTED, as gRPC specifies, where
//! tonic's codec says OUT_OF_RANGE.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, ready};
use std::time::{Duration, Instant};

use bytes::Bytes;
use http_body::Frame;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_util::sync::{CancellationToken, WaitForCancellationFutureOwned};
use tonic::transport::server::{Connected, TcpConnectInfo, TlsConnectInfo};

use super::metrics;

/// What a connection may do ([`super::ServerConfig`]'s connection settings).
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// A connection that has opened no stream this long after it was accepted (the TLS
    /// handshake, HTTP/2's preface and its first request included) is closed.
    pub handshake_timeout: Duration,
    /// A connection without an open stream for this long is closed (clients reconnect on
    /// their next call).
    pub idle_timeout: Duration,
    /// Most connections open at once; more are closed as soon as they are accepted.
    pub max_connections: usize,
}

/// How often a connection with no deadline near checks its state, and how soon a draining
/// server closes a connection left without streams.
const DRAIN_CHECK: Duration = Duration::from_millis(50);

/// One connection's state, shared by its [`Conn`] and the layer.
pub struct ConnState {
    accepted: Instant,
    /// Streams open now.
    active: AtomicUsize,
    /// Streams opened since it was accepted.
    opened: AtomicU64,
    /// When its last stream ended (or it was accepted).
    idle_since: Mutex<Instant>,
}

impl ConnState {
    fn idle_for(&self) -> Duration {
        self.idle_since.lock().map_or(Duration::ZERO, |t| t.elapsed())
    }
}

/// Every open connection, the drain signal and the cut.
#[derive(Default)]
pub struct Connections {
    open: Mutex<HashMap<SocketAddr, Arc<ConnState>>>,
    /// Set when the server stops accepting: streams end, connections without streams close.
    drain: CancellationToken,
    /// Set at the drain deadline: every connection closes now.
    cut: CancellationToken,
    /// Response streams open now, over every connection.
    streams: AtomicUsize,
}

impl Connections {
    /// Connections open now.
    pub fn len(&self) -> usize {
        self.open.lock().map_or(0, |m| m.len())
    }

    /// Whether no connection is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Response streams open now.
    pub fn streams(&self) -> usize {
        self.streams.load(Ordering::Relaxed)
    }

    /// Starts draining: open streams end after their current message, idle connections close.
    pub fn drain(&self) {
        self.drain.cancel();
    }

    /// Closes every connection now (the drain deadline).
    pub fn cut(&self) {
        self.cut.cancel();
    }

    fn state(&self, addr: Option<SocketAddr>) -> Option<Arc<ConnState>> {
        let addr = addr?;
        self.open.lock().ok()?.get(&addr).cloned()
    }
}

/// An accepted connection under the limits (module docs).
pub struct Conn {
    io: TcpStream,
    addr: SocketAddr,
    state: Arc<ConnState>,
    registry: Arc<Connections>,
    limits: Limits,
    check: Pin<Box<tokio::time::Sleep>>,
    drain: Pin<Box<WaitForCancellationFutureOwned>>,
    cut: Pin<Box<WaitForCancellationFutureOwned>>,
    closed: Option<&'static str>,
}

impl Conn {
    fn new(io: TcpStream, addr: SocketAddr, registry: Arc<Connections>, limits: Limits) -> Self {
        let now = Instant::now();
        let state = Arc::new(ConnState {
            accepted: now,
            active: AtomicUsize::new(0),
            opened: AtomicU64::new(0),
            idle_since: Mutex::new(now),
        });
        if let Ok(mut open) = registry.open.lock() {
            open.insert(addr, state.clone());
        }
        let first = limits.handshake_timeout.min(limits.idle_timeout);
        Self {
            io,
            addr,
            state,
            drain: Box::pin(registry.drain.clone().cancelled_owned()),
            cut: Box::pin(registry.cut.clone().cancelled_owned()),
            registry,
            limits,
            check: Box::pin(tokio::time::sleep(first)),
            closed: None,
        }
    }

    /// Why the connection must close now, if it must; otherwise arms the next check.
    fn must_close(&mut self, cx: &mut Context<'_>) -> Option<&'static str> {
        if let Some(why) = self.closed {
            return Some(why);
        }
        let why = self.why_close(cx);
        if let Some(why) = why {
            metrics::connection_closed(why);
            self.closed = Some(why);
        }
        why
    }

    fn why_close(&mut self, cx: &mut Context<'_>) -> Option<&'static str> {
        if self.cut.as_mut().poll(cx).is_ready() {
            return Some("drain_deadline");
        }
        let draining = self.drain.as_mut().poll(cx).is_ready();
        loop {
            let active = self.state.active.load(Ordering::Relaxed);
            let opened = self.state.opened.load(Ordering::Relaxed);
            // A connection that never opened a stream (half-open, or a TLS handshake and
            // nothing after it) has nothing in flight and closes at once; one that has had
            // streams is closed by HTTP/2's graceful shutdown once its answers are written
            // (closing it here could cut an answer still in the socket's buffer).
            if draining && opened == 0 {
                return Some("drain");
            }
            let next = if active > 0 {
                self.limits.idle_timeout
            } else if opened == 0 {
                let waited = self.state.accepted.elapsed();
                if waited >= self.limits.handshake_timeout {
                    return Some("handshake_timeout");
                }
                self.limits.handshake_timeout - waited
            } else {
                let idle = self.state.idle_for();
                if idle >= self.limits.idle_timeout {
                    return Some("idle_timeout");
                }
                self.limits.idle_timeout - idle
            };
            let next = if draining { next.min(DRAIN_CHECK) } else { next };
            self.check.as_mut().reset(tokio::time::Instant::now() + next);
            if self.check.as_mut().poll(cx).is_pending() {
                return None;
            }
        }
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        if let Ok(mut open) = self.registry.open.lock()
            && open.get(&self.addr).is_some_and(|s| Arc::ptr_eq(s, &self.state))
        {
            open.remove(&self.addr);
        }
    }
}

fn closed(why: &'static str) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::ConnectionAborted, format!("connection closed: {why}"))
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        if let Some(why) = this.must_close(cx) {
            return Poll::Ready(Err(closed(why)));
        }
        Pin::new(&mut this.io).poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        if this.cut.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Err(closed("drain_deadline")));
        }
        Pin::new(&mut this.io).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        if this.cut.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Err(closed("drain_deadline")));
        }
        Pin::new(&mut this.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl Connected for Conn {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.io.connect_info()
    }
}

/// The accept loop's stream of connections: TCP_NODELAY on each, the cap enforced.
pub struct Incoming {
    listener: TcpListener,
    registry: Arc<Connections>,
    limits: Limits,
}

impl Incoming {
    /// Accepts on `listener` into `registry` under `limits`.
    pub fn new(listener: TcpListener, registry: Arc<Connections>, limits: Limits) -> Self {
        Self { listener, registry, limits }
    }
}

impl tokio_stream::Stream for Incoming {
    type Item = std::io::Result<Conn>;

    fn poll_next(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = self.get_mut();
        loop {
            let (tcp, addr) = match ready!(this.listener.poll_accept(cx)) {
                Ok(c) => c,
                Err(e) => return Poll::Ready(Some(Err(e))),
            };
            if this.registry.len() >= this.limits.max_connections {
                metrics::rejected("connections");
                tracing::warn!(
                    peer = %addr,
                    max = this.limits.max_connections,
                    "connection refused: the server holds --max-connections already"
                );
                drop(tcp);
                continue;
            }
            let _ = tcp.set_nodelay(true);
            return Poll::Ready(Some(Ok(Conn::new(tcp, addr, this.registry.clone(), this.limits))));
        }
    }
}

/// The tower layer of [`TrackStreams`].
#[derive(Clone)]
pub struct TrackStreamsLayer {
    registry: Arc<Connections>,
}

impl TrackStreamsLayer {
    /// Tracks the streams of `registry`'s connections.
    pub fn new(registry: Arc<Connections>) -> Self {
        Self { registry }
    }
}

impl<S> tower_layer::Layer<S> for TrackStreamsLayer {
    type Service = TrackStreams<S>;

    fn layer(&self, inner: S) -> Self::Service {
        TrackStreams { inner, registry: self.registry.clone() }
    }
}

/// Counts each connection's open streams and ends them when the server drains (module docs).
#[derive(Clone)]
pub struct TrackStreams<S> {
    inner: S,
    registry: Arc<Connections>,
}

/// An open stream: given back when its response body is dropped.
struct StreamGuard {
    state: Option<Arc<ConnState>>,
    registry: Arc<Connections>,
}

impl StreamGuard {
    fn open(registry: &Arc<Connections>, state: Option<Arc<ConnState>>) -> Self {
        registry.streams.fetch_add(1, Ordering::Relaxed);
        if let Some(s) = &state {
            s.active.fetch_add(1, Ordering::Relaxed);
            s.opened.fetch_add(1, Ordering::Relaxed);
        }
        Self { state, registry: registry.clone() }
    }
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.registry.streams.fetch_sub(1, Ordering::Relaxed);
        if let Some(s) = &self.state {
            if let Ok(mut t) = s.idle_since.lock() {
                *t = Instant::now();
            }
            s.active.fetch_sub(1, Ordering::Relaxed);
        }
    }
}

fn peer<B>(req: &http::Request<B>) -> Option<SocketAddr> {
    let ext = req.extensions();
    ext.get::<TcpConnectInfo>().and_then(|i| i.remote_addr).or_else(|| {
        ext.get::<TlsConnectInfo<TcpConnectInfo>>().and_then(|i| i.get_ref().remote_addr)
    })
}

impl<S, B, ResBody> tower_service::Service<http::Request<B>> for TrackStreams<S>
where
    S: tower_service::Service<http::Request<B>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
    ResBody: http_body::Body<Data = Bytes>,
{
    type Response = http::Response<Tracked<ResBody>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let guard = StreamGuard::open(&self.registry, self.registry.state(peer(&req)));
        // Only streams are ended early: a unary answer between its message and its trailers
        // must not be cut.
        let drain = STREAMING.contains(&req.uri().path()).then(|| self.registry.drain.clone());
        let fut = self.inner.call(req);
        Box::pin(async move {
            let mut res = fut.await?;
            resource_exhausted_for_size(res.headers_mut());
            Ok(res.map(|inner| Tracked {
                inner,
                drain: drain.map(|d| Box::pin(d.cancelled_owned())),
                ended: false,
                _guard: guard,
            }))
        })
    }
}

/// tonic's codec answers a message over the size limit OUT_OF_RANGE; gRPC specifies
/// RESOURCE_EXHAUSTED for it (in the trailers, or the headers of a trailers-only response).
fn resource_exhausted_for_size(headers: &mut http::HeaderMap) {
    let oversized = headers.get("grpc-status").is_some_and(|s| s == "11")
        && headers.get("grpc-message").and_then(|m| m.to_str().ok()).is_some_and(|m| {
            m.contains("message%20length%20too%20large") || m.contains("message length too large")
        });
    if oversized {
        headers.insert("grpc-status", http::HeaderValue::from_static("8"));
        metrics::rejected("message_size");
    }
}

/// The streaming methods the drain ends between messages (every other call runs to its answer
/// or to the drain deadline).
const STREAMING: [&str; 4] = [
    "/hint.planner.v1.Planner/PlanStream",
    "/grpc.health.v1.Health/Watch",
    "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
];

/// A response body that ends with UNAVAILABLE once the server drains, between messages (for the
/// streaming methods).
pub struct Tracked<B> {
    inner: B,
    drain: Option<Pin<Box<WaitForCancellationFutureOwned>>>,
    ended: bool,
    _guard: StreamGuard,
}

impl<B> http_body::Body for Tracked<B>
where
    B: http_body::Body<Data = Bytes> + Unpin,
{
    type Data = Bytes;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        if this.ended {
            return Poll::Ready(None);
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                let frame = match frame.into_trailers() {
                    Ok(mut trailers) => {
                        resource_exhausted_for_size(&mut trailers);
                        Frame::trailers(trailers)
                    }
                    Err(frame) => frame,
                };
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Pending
                if this.drain.as_mut().is_some_and(|d| d.as_mut().poll(cx).is_ready()) =>
            {
                // Between messages of a stream: end it, so the client reconnects elsewhere.
                this.ended = true;
                metrics::stream_ended_by_drain();
                let mut trailers = http::HeaderMap::new();
                trailers.insert("grpc-status", http::HeaderValue::from_static("14"));
                trailers.insert(
                    "grpc-message",
                    http::HeaderValue::from_static("the server is shutting down; reconnect"),
                );
                Poll::Ready(Some(Ok(Frame::trailers(trailers))))
            }
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.ended || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}
