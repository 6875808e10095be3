//! Transport limits of the gRPC listener: HTTP/2 stream concurrency and keepalive (set on the
//! tonic server), TCP keepalive and an idle timeout (on each accepted connection, [`Conn`]), and
//! the cap on open `StreamActions` streams per connection and in total ([`ActionStreams`]).
//!
//! Each accepted connection carries a [`Connection`]: the calls in flight on it (counted by the
//! call layer) and its open action streams. tonic puts it into every request's extensions as a
//! [`ConnInfo`] (behind TLS too), which is how the call layer and the Policy service find it.
//! A connection with no call in flight for the idle timeout is closed (its reads end), so that
//! idle or half-open connections, and connections that never send a request, do not pile up; a
//! stream open on it, however quiet, is a call in flight and keeps it.
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::{Instant, Sleep};
use tokio_stream::{Stream, StreamExt as _};
use tonic::transport::server::{Connected, TcpIncoming};

use crate::config::check::ConfigError;

/// Default `SETTINGS_MAX_CONCURRENT_STREAMS` of each HTTP/2 connection.
pub const DEFAULT_HTTP2_MAX_CONCURRENT_STREAMS: u32 = 256;
/// Default interval of HTTP/2 keepalive pings, in seconds.
pub const DEFAULT_HTTP2_KEEPALIVE_SECS: f64 = 60.0;
/// Default time a keepalive ping may go unanswered before the connection is closed, in seconds.
pub const DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_SECS: f64 = 20.0;
/// Default idle time before the kernel's TCP keepalive probes start, in seconds.
pub const DEFAULT_TCP_KEEPALIVE_SECS: u64 = 60;
/// Default time a connection with no call in flight stays open, in seconds.
pub const DEFAULT_IDLE_TIMEOUT_SECS: f64 = 300.0;
/// Default largest number of open `StreamActions` streams on one connection.
pub const DEFAULT_MAX_ACTION_STREAMS_PER_CONNECTION: usize = 128;
/// Default largest number of open `StreamActions` streams in total.
pub const DEFAULT_MAX_ACTION_STREAMS: usize = 1024;
/// Longest time option accepted, in seconds (one week).
const MAX_SECS: f64 = 7.0 * 86_400.0;
/// Largest TCP keepalive idle time Linux accepts (`TCP_KEEPIDLE`), in seconds.
const MAX_TCP_KEEPALIVE_SECS: u64 = 32_767;

/// The transport limits, checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransportConfig {
    /// `SETTINGS_MAX_CONCURRENT_STREAMS` of each connection: a client's further calls wait.
    pub http2_max_concurrent_streams: u32,
    /// Interval of HTTP/2 keepalive pings; `None`: no pings.
    pub http2_keepalive_interval: Option<Duration>,
    /// Time a ping may go unanswered before the connection is closed.
    pub http2_keepalive_timeout: Duration,
    /// Idle time before TCP keepalive probes; `None`: off.
    pub tcp_keepalive: Option<Duration>,
    /// Time a connection with no call in flight stays open; `None`: for ever.
    pub idle_timeout: Option<Duration>,
    /// Largest number of open `StreamActions` streams on one connection.
    pub max_action_streams_per_connection: usize,
    /// Largest number of open `StreamActions` streams in total.
    pub max_action_streams: usize,
}

impl Default for TransportConfig {
    fn default() -> Self {
        TransportConfig {
            http2_max_concurrent_streams: DEFAULT_HTTP2_MAX_CONCURRENT_STREAMS,
            http2_keepalive_interval: Some(Duration::from_secs_f64(DEFAULT_HTTP2_KEEPALIVE_SECS)),
            http2_keepalive_timeout: Duration::from_secs_f64(DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_SECS),
            tcp_keepalive: Some(Duration::from_secs(DEFAULT_TCP_KEEPALIVE_SECS)),
            idle_timeout: Some(Duration::from_secs_f64(DEFAULT_IDLE_TIMEOUT_SECS)),
            max_action_streams_per_connection: DEFAULT_MAX_ACTION_STREAMS_PER_CONNECTION,
            max_action_streams: DEFAULT_MAX_ACTION_STREAMS,
        }
    }
}

/// The transport options as given (`None`: the default).
#[derive(Debug, Clone, Copy, Default)]
pub struct TransportOptions {
    /// `--http2-max-concurrent-streams`.
    pub http2_max_concurrent_streams: Option<u32>,
    /// `--http2-keepalive-secs` (0: off).
    pub http2_keepalive_secs: Option<f64>,
    /// `--http2-keepalive-timeout-secs`.
    pub http2_keepalive_timeout_secs: Option<f64>,
    /// `--tcp-keepalive-secs` (0: off).
    pub tcp_keepalive_secs: Option<u64>,
    /// `--idle-timeout-secs` (0: off).
    pub idle_timeout_secs: Option<f64>,
    /// `--max-action-streams-per-connection`.
    pub max_action_streams_per_connection: Option<usize>,
    /// `--max-action-streams`.
    pub max_action_streams: Option<usize>,
}

/// A number of seconds in [0, one week]; 0 is `None` when `zero_is_off`, else refused.
fn seconds(name: &str, v: Option<f64>, default: f64, zero_is_off: bool) -> Result<Option<Duration>, ConfigError> {
    let v = v.unwrap_or(default);
    if !(0.0..=MAX_SECS).contains(&v) {
        return Err(ConfigError(format!("{name} is {v}, must be a number of seconds in [0, {MAX_SECS}]")));
    }
    if v == 0.0 {
        return if zero_is_off { Ok(None) } else { Err(ConfigError(format!("{name} must be more than 0"))) };
    }
    if v < 0.001 {
        return Err(ConfigError(format!(
            "{name} is {v}, at least 0.001 (a millisecond){}",
            if zero_is_off { " or 0 (off)" } else { "" }
        )));
    }
    Ok(Some(Duration::from_secs_f64(v)))
}

impl TransportConfig {
    /// Checks the options: counts at least 1, times in seconds within [0.001, one week] (0 turns
    /// off keepalives and the idle timeout), and caps that can be reached: at most as many
    /// action streams per connection as HTTP/2 streams, and in total at least as many as per
    /// connection.
    pub fn new(o: TransportOptions) -> Result<Self, ConfigError> {
        let d = TransportConfig::default();
        let http2_max_concurrent_streams = o.http2_max_concurrent_streams.unwrap_or(d.http2_max_concurrent_streams);
        if http2_max_concurrent_streams == 0 {
            return Err(ConfigError("http2_max_concurrent_streams must be at least 1".into()));
        }
        let http2_keepalive_interval =
            seconds("http2_keepalive_secs", o.http2_keepalive_secs, DEFAULT_HTTP2_KEEPALIVE_SECS, true)?;
        let http2_keepalive_timeout = seconds(
            "http2_keepalive_timeout_secs",
            o.http2_keepalive_timeout_secs,
            DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_SECS,
            false,
        )?
        .unwrap_or(d.http2_keepalive_timeout);
        let tcp = o.tcp_keepalive_secs.unwrap_or(DEFAULT_TCP_KEEPALIVE_SECS);
        if tcp > MAX_TCP_KEEPALIVE_SECS {
            return Err(ConfigError(format!(
                "tcp_keepalive_secs is {tcp}, at most {MAX_TCP_KEEPALIVE_SECS} (or 0: off)"
            )));
        }
        let tcp_keepalive = (tcp > 0).then(|| Duration::from_secs(tcp));
        let idle_timeout = seconds("idle_timeout_secs", o.idle_timeout_secs, DEFAULT_IDLE_TIMEOUT_SECS, true)?;
        let per_connection = o.max_action_streams_per_connection.unwrap_or(d.max_action_streams_per_connection);
        let total = o.max_action_streams.unwrap_or(d.max_action_streams);
        if per_connection == 0 || total == 0 {
            return Err(ConfigError(
                "max_action_streams_per_connection and max_action_streams must be at least 1".into(),
            ));
        }
        if per_connection > http2_max_concurrent_streams as usize {
            return Err(ConfigError(format!(
                "max_action_streams_per_connection is {per_connection}, more than http2_max_concurrent_streams \
                 ({http2_max_concurrent_streams}): it could never be reached"
            )));
        }
        if total < per_connection {
            return Err(ConfigError(format!(
                "max_action_streams is {total}, less than max_action_streams_per_connection ({per_connection})"
            )));
        }
        Ok(TransportConfig {
            http2_max_concurrent_streams,
            http2_keepalive_interval,
            http2_keepalive_timeout,
            tcp_keepalive,
            idle_timeout,
            max_action_streams_per_connection: per_connection,
            max_action_streams: total,
        })
    }
}

/// The state of one accepted connection.
#[derive(Debug)]
pub struct Connection {
    /// The peer's address.
    pub remote: Option<SocketAddr>,
    calls: AtomicUsize,
    /// When the last call ended (or the connection was accepted).
    last_call: Mutex<Instant>,
    action_streams: AtomicUsize,
}

impl Connection {
    fn new(remote: Option<SocketAddr>) -> Self {
        Connection {
            remote,
            calls: AtomicUsize::new(0),
            last_call: Mutex::new(Instant::now()),
            action_streams: AtomicUsize::new(0),
        }
    }

    /// Counts a call until the guard is dropped.
    pub fn call(self: &Arc<Self>) -> CallGuard {
        self.calls.fetch_add(1, Ordering::SeqCst);
        CallGuard(self.clone())
    }

    /// Calls in flight.
    pub fn calls(&self) -> usize {
        self.calls.load(Ordering::SeqCst)
    }

    /// When the connection becomes idle for `idle`: `None` while a call is in flight.
    fn idle_at(&self, idle: Duration) -> Option<Instant> {
        if self.calls() > 0 {
            return None;
        }
        let last = *self.last_call.lock().unwrap_or_else(|p| p.into_inner());
        // A call that started after the check is seen at the next one.
        Some(last + idle)
    }
}

/// A call in flight on a connection.
#[derive(Debug)]
pub struct CallGuard(Arc<Connection>);

impl Drop for CallGuard {
    fn drop(&mut self) {
        *self.0.last_call.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
        self.0.calls.fetch_sub(1, Ordering::SeqCst);
    }
}

/// What tonic puts into the extensions of every request of a connection.
#[derive(Clone, Debug)]
pub struct ConnInfo(pub Arc<Connection>);

impl ConnInfo {
    /// The connection of a request, if it came through [`incoming`].
    pub fn of(extensions: &http::Extensions) -> Option<Arc<Connection>> {
        extensions.get::<ConnInfo>().map(|c| c.0.clone())
    }
}

/// An accepted TCP connection that ends its reads once it has been idle for the idle timeout.
pub struct Conn {
    io: TcpStream,
    info: ConnInfo,
    idle: Option<(Duration, Pin<Box<Sleep>>)>,
    closed: bool,
}

impl Conn {
    fn new(io: TcpStream, idle: Option<Duration>) -> Self {
        let info = ConnInfo(Arc::new(Connection::new(io.peer_addr().ok())));
        let idle = idle.map(|d| (d, Box::pin(tokio::time::sleep(d))));
        Conn { io, info, idle, closed: false }
    }

    /// Whether the idle timeout has passed (and the reads end); re-arms the timer otherwise.
    fn idle_expired(&mut self, cx: &mut Context<'_>) -> bool {
        let Some((idle, timer)) = self.idle.as_mut() else { return false };
        while timer.as_mut().poll(cx).is_ready() {
            let now = Instant::now();
            match self.info.0.idle_at(*idle) {
                Some(at) if at <= now => {
                    tracing::debug!(peer = ?self.info.0.remote, idle_secs = idle.as_secs_f64(), "closing an idle connection");
                    return true;
                }
                Some(at) => timer.as_mut().reset(at),
                None => timer.as_mut().reset(now + *idle),
            }
        }
        false
    }
}

impl Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> ConnInfo {
        self.info.clone()
    }
}

impl AsyncRead for Conn {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        if this.closed || this.idle_expired(cx) {
            // The end of the input: the HTTP/2 connection ends and the socket is closed.
            this.closed = true;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut this.io).poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write(cx, buf)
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
        Pin::new(&mut self.get_mut().io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

/// The connections accepted on `listener`: TCP_NODELAY (without it Nagle's algorithm and delayed
/// ACKs stall replies by 40 ms), TCP keepalive and the idle timeout as configured.
pub fn incoming(
    listener: TcpListener,
    config: &TransportConfig,
) -> impl Stream<Item = std::io::Result<Conn>> + Send + 'static {
    let idle = config.idle_timeout;
    TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(config.tcp_keepalive)
        .map(move |accepted| accepted.map(|io| Conn::new(io, idle)))
}

/// Why an action stream was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StreamRefused {
    /// The connection has as many open streams as it may.
    #[error(
        "this connection already has {0} open StreamActions streams, the limit \
         (--max-action-streams-per-connection); close one, or open another connection"
    )]
    PerConnection(usize),
    /// The daemon has as many open streams as it may.
    #[error("prrd already has {0} open StreamActions streams, the limit (--max-action-streams); retry later")]
    Total(usize),
}

/// Open `StreamActions` streams, per connection and in total.
#[derive(Debug)]
pub struct ActionStreams {
    per_connection: usize,
    total: usize,
    open: AtomicUsize,
}

/// An open action stream; its place is freed when dropped.
#[derive(Debug)]
pub struct StreamSlot {
    streams: Arc<ActionStreams>,
    connection: Option<Arc<Connection>>,
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        if let Some(c) = &self.connection {
            c.action_streams.fetch_sub(1, Ordering::SeqCst);
        }
        self.streams.open.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Takes a place if `count` is below `max`.
fn take(count: &AtomicUsize, max: usize) -> bool {
    count.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < max).then_some(n + 1)).is_ok()
}

impl ActionStreams {
    /// The caps of `config`.
    pub fn new(config: &TransportConfig) -> Arc<Self> {
        Arc::new(ActionStreams {
            per_connection: config.max_action_streams_per_connection,
            total: config.max_action_streams,
            open: AtomicUsize::new(0),
        })
    }

    /// Open streams in total.
    pub fn open(&self) -> usize {
        self.open.load(Ordering::SeqCst)
    }

    /// A place for a new stream on `connection` (`None`: a connection not from [`incoming`],
    /// counted in the total only).
    pub fn open_stream(self: &Arc<Self>, connection: Option<Arc<Connection>>) -> Result<StreamSlot, StreamRefused> {
        if !take(&self.open, self.total) {
            return Err(StreamRefused::Total(self.total));
        }
        if let Some(c) = &connection
            && !take(&c.action_streams, self.per_connection)
        {
            self.open.fetch_sub(1, Ordering::SeqCst);
            return Err(StreamRefused::PerConnection(self.per_connection));
        }
        Ok(StreamSlot { streams: self.clone(), connection })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options() -> TransportOptions {
        TransportOptions::default()
    }

    #[test]
    fn defaults_and_bad_values() {
        assert_eq!(TransportConfig::new(options()).unwrap(), TransportConfig::default());
        let off = TransportConfig::new(TransportOptions {
            http2_keepalive_secs: Some(0.0),
            tcp_keepalive_secs: Some(0),
            idle_timeout_secs: Some(0.0),
            ..options()
        })
        .unwrap();
        assert_eq!((off.http2_keepalive_interval, off.tcp_keepalive, off.idle_timeout), (None, None, None));
        let bad: [(TransportOptions, &str); 10] = [
            (TransportOptions { http2_max_concurrent_streams: Some(0), ..options() }, "http2_max_concurrent_streams"),
            (TransportOptions { http2_keepalive_secs: Some(-1.0), ..options() }, "http2_keepalive_secs"),
            (TransportOptions { http2_keepalive_secs: Some(f64::NAN), ..options() }, "http2_keepalive_secs"),
            (TransportOptions { http2_keepalive_timeout_secs: Some(0.0), ..options() }, "more than 0"),
            (TransportOptions { idle_timeout_secs: Some(f64::INFINITY), ..options() }, "idle_timeout_secs"),
            (TransportOptions { idle_timeout_secs: Some(1e-9), ..options() }, "at least 0.001"),
            (TransportOptions { tcp_keepalive_secs: Some(40_000), ..options() }, "tcp_keepalive_secs"),
            (TransportOptions { max_action_streams: Some(0), ..options() }, "at least 1"),
            (
                TransportOptions {
                    http2_max_concurrent_streams: Some(8),
                    max_action_streams_per_connection: Some(9),
                    ..options()
                },
                "never be reached",
            ),
            (
                TransportOptions {
                    max_action_streams: Some(2),
                    max_action_streams_per_connection: Some(3),
                    ..options()
                },
                "less than",
            ),
        ];
        for (o, want) in bad {
            let e = TransportConfig::new(o).unwrap_err();
            assert!(e.0.contains(want), "`{}` lacks `{want}`", e.0);
        }
    }

    #[test]
    fn stream_places_per_connection_and_in_total() {
        let config =
            TransportConfig { max_action_streams_per_connection: 2, max_action_streams: 3, ..Default::default() };
        let streams = ActionStreams::new(&config);
        let (a, b) = (Arc::new(Connection::new(None)), Arc::new(Connection::new(None)));
        let a1 = streams.open_stream(Some(a.clone())).unwrap();
        let _a2 = streams.open_stream(Some(a.clone())).unwrap();
        assert_eq!(streams.open_stream(Some(a.clone())).unwrap_err(), StreamRefused::PerConnection(2));
        let _b1 = streams.open_stream(Some(b.clone())).unwrap();
        assert_eq!(streams.open_stream(Some(b.clone())).unwrap_err(), StreamRefused::Total(3));
        assert_eq!(streams.open(), 3);
        drop(a1);
        let _b2 = streams.open_stream(Some(b.clone())).unwrap();
        assert_eq!(streams.open_stream(Some(a)).unwrap_err(), StreamRefused::Total(3));
        let message = StreamRefused::PerConnection(2).to_string();
        assert!(message.contains("--max-action-streams-per-connection"), "{message}");
    }

    #[tokio::test]
    async fn accepted_connections_have_tcp_keepalive_and_nodelay() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let config = TransportConfig { tcp_keepalive: Some(Duration::from_secs(7)), ..Default::default() };
        let mut accepted = Box::pin(incoming(listener, &config));
        let _client = TcpStream::connect(addr).await.unwrap();
        let conn = accepted.next().await.unwrap().unwrap();
        assert!(rustix::net::sockopt::socket_keepalive(&conn.io).unwrap());
        assert_eq!(rustix::net::sockopt::tcp_keepidle(&conn.io).unwrap(), Duration::from_secs(7));
        assert!(conn.io.nodelay().unwrap());
        assert_eq!(conn.connect_info().0.remote, Some(_client.local_addr().unwrap()));
    }
}
