//! Several replicas behind one channel: tonic's balanced channel (tower's power-of-two-choices
//! balancer) fed by a discovery stream that this module writes.
//!
//! Each replica has a watcher: its own connection with a `grpc.health.v1.Health/Watch` stream.
//! The replica is in rotation while that stream says SERVING, and leaves it the moment the stream
//! says otherwise or breaks: a replica that is killed drops its connections, a replica that
//! drains goes NOT_SERVING first, and one that is not ready yet is not sent calls. A replica out
//! of rotation is watched again after a backoff (100 ms doubling to 2 s), and comes back when it
//! answers SERVING. A server without grpc.health.v1 (UNIMPLEMENTED) stays in rotation. A
//! `dns:///host:port` address is resolved with the system's resolver when connecting and every
//! [`DNS_REFRESH`] after: new addresses get a watcher, vanished ones leave rotation.
//!
//! A call that the balancer sent to a replica that died before its watcher saw it fails with
//! UNAVAILABLE: [`crate::retry`] sends it again, and by then the replica is out of rotation.
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::net::SocketAddr;
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::channel::Change;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

use crate::remote::Targets;
use crate::{BearerToken, Remote};

/// How often a `dns:///` address is resolved again.
pub const DNS_REFRESH: Duration = Duration::from_secs(30);
/// How long [`connect`] waits for a first replica to be in rotation.
const FIRST_REPLICA: Duration = Duration::from_secs(5);
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// Each replica's state, by key (its URL): `Ok` in rotation, `Err` why not.
type Rotation = BTreeMap<String, Result<(), String>>;
type Changes = mpsc::Sender<Change<String, Endpoint>>;

/// A balanced channel over the replicas of `remote`; returns once one of them is in rotation.
pub(crate) async fn connect(remote: &Remote) -> anyhow::Result<Channel> {
    let (channel, changes) = Channel::balance_channel::<String>(64);
    let (rotation, mut seen) = watch::channel(Rotation::new());
    // With a list, connecting fails as soon as every replica has failed once.
    let expected = match remote.targets() {
        Targets::One(_) => Some(1),
        Targets::List(urls) => Some(urls.len()),
        Targets::Dns { .. } => None,
    };
    match remote.targets() {
        Targets::One(url) => spawn_watcher(remote, url.clone(), changes, rotation)?,
        Targets::List(urls) => {
            for url in urls {
                spawn_watcher(remote, url.clone(), changes.clone(), rotation.clone())?;
            }
        }
        Targets::Dns { host, port, https } => {
            let scheme = if *https { "https" } else { "http" };
            tokio::spawn(resolve(remote.clone(), host.clone(), *port, scheme, changes, rotation));
        }
    }
    let settled = |r: &Rotation| {
        r.values().any(|s| s.is_ok()) || expected.is_some_and(|n| r.len() >= n && r.values().all(|s| s.is_err()))
    };
    let _ = tokio::time::timeout(FIRST_REPLICA, seen.wait_for(settled)).await;
    if !seen.borrow().values().any(|s| s.is_ok()) {
        let why: Vec<String> = seen
            .borrow()
            .iter()
            .map(|(k, s)| format!("{k}: {}", s.as_ref().err().map_or("in rotation", |e| e.as_str())))
            .collect();
        anyhow::bail!(
            "cannot connect to any prrd of `{}`: {}",
            remote.addr,
            if why.is_empty() { "no address yet".to_string() } else { why.join("; ") }
        );
    }
    Ok(channel)
}

/// Starts the watcher of the replica at `url`.
fn spawn_watcher(
    remote: &Remote,
    url: String,
    changes: Changes,
    rotation: watch::Sender<Rotation>,
) -> anyhow::Result<()> {
    let endpoint = remote.endpoint(&url)?;
    tokio::spawn(watch_replica(url, endpoint, remote.token().clone(), changes, rotation));
    Ok(())
}

/// Keeps the replica `key` in rotation while its health stream says SERVING; ends when the
/// balanced channel is dropped.
async fn watch_replica(
    key: String,
    endpoint: Endpoint,
    token: BearerToken,
    changes: Changes,
    rotation: watch::Sender<Rotation>,
) {
    // The watch connection notices a replica that vanished without closing it (a partitioned
    // host) by its HTTP/2 pings.
    let probe = endpoint
        .clone()
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(5))
        .keep_alive_while_idle(true);
    let mut member = Member { key, endpoint, in_rotation: false, changes: changes.clone(), rotation };
    let watching = async {
        let mut backoff = BACKOFF_MIN;
        loop {
            let why = member.watch(&probe, &token, &mut backoff).await;
            if member.set(Err(why)).await.is_err() {
                return;
            }
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(BACKOFF_MAX);
        }
    };
    tokio::select! {
        () = watching => {}
        () = changes.closed() => {}
    }
}

/// One replica's place in the balancer.
struct Member {
    key: String,
    endpoint: Endpoint,
    in_rotation: bool,
    changes: Changes,
    rotation: watch::Sender<Rotation>,
}

impl Member {
    /// Watches the replica's health until the stream fails; returns why.
    async fn watch(&mut self, probe: &Endpoint, token: &BearerToken, backoff: &mut Duration) -> String {
        let channel = match probe.connect().await {
            Ok(c) => c,
            Err(e) => return format!("cannot connect: {}", source_text(&e)),
        };
        let mut health = HealthClient::new(InterceptedService::new(channel, token.clone()));
        let mut stream = match health.watch(HealthCheckRequest { service: String::new() }).await {
            Ok(s) => s.into_inner(),
            Err(s) if s.code() == tonic::Code::Unimplemented => {
                if self.set(Ok(())).await.is_err() {
                    return "the channel is closed".into();
                }
                // Nothing to watch: it stays in rotation until the channel is dropped.
                return std::future::pending().await;
            }
            Err(s) => return format!("health: {} ({:?})", s.message(), s.code()),
        };
        loop {
            match stream.message().await {
                Ok(Some(r)) if r.status() == ServingStatus::Serving => {
                    *backoff = BACKOFF_MIN;
                    if self.set(Ok(())).await.is_err() {
                        return "the channel is closed".into();
                    }
                }
                Ok(Some(r)) => {
                    if self.set(Err(format!("health {}", r.status().as_str_name()))).await.is_err() {
                        return "the channel is closed".into();
                    }
                }
                Ok(None) => return "the health stream ended".into(),
                Err(s) => return format!("health stream: {} ({:?})", s.message(), s.code()),
            }
        }
    }

    /// Puts the replica in rotation (`Ok`) or takes it out; `Err` when the channel is gone.
    async fn set(&mut self, state: Result<(), String>) -> Result<(), ()> {
        let now_in = state.is_ok();
        if now_in != self.in_rotation {
            let change = if now_in {
                Change::Insert(self.key.clone(), self.endpoint.clone())
            } else {
                Change::Remove(self.key.clone())
            };
            self.changes.send(change).await.map_err(|_| ())?;
            self.in_rotation = now_in;
        }
        self.rotation.send_modify(|r| {
            r.insert(self.key.clone(), state);
        });
        Ok(())
    }
}

/// The innermost cause of a transport error (tonic's own text is "transport error").
fn source_text(e: &(dyn std::error::Error + 'static)) -> String {
    let mut inner = e;
    while let Some(s) = inner.source() {
        inner = s;
    }
    inner.to_string()
}

/// Resolves `host` every [`DNS_REFRESH`] and keeps one watcher per address it resolves to.
async fn resolve(
    remote: Remote,
    host: String,
    port: u16,
    scheme: &'static str,
    changes: Changes,
    rotation: watch::Sender<Rotation>,
) {
    let name = format!("dns:///{host}:{port}");
    let mut watchers: HashMap<SocketAddr, tokio::task::JoinHandle<()>> = HashMap::new();
    loop {
        match tokio::net::lookup_host((host.as_str(), port)).await {
            Ok(found) => {
                rotation.send_modify(|r| {
                    r.remove(&name);
                });
                let now: BTreeSet<SocketAddr> = found.collect();
                let gone: Vec<SocketAddr> = watchers.keys().filter(|a| !now.contains(a)).copied().collect();
                for addr in gone {
                    let key = format!("{scheme}://{addr}");
                    if let Some(w) = watchers.remove(&addr) {
                        w.abort();
                    }
                    if changes.send(Change::Remove(key.clone())).await.is_err() {
                        return;
                    }
                    rotation.send_modify(|r| {
                        r.remove(&key);
                    });
                }
                for addr in now {
                    if watchers.contains_key(&addr) {
                        continue;
                    }
                    let key = format!("{scheme}://{addr}");
                    let endpoint = match remote.endpoint(&key) {
                        Ok(e) => e,
                        Err(e) => {
                            rotation.send_modify(|r| {
                                r.insert(key.clone(), Err(format!("{e:#}")));
                            });
                            continue;
                        }
                    };
                    let task = watch_replica(key, endpoint, remote.token().clone(), changes.clone(), rotation.clone());
                    watchers.insert(addr, tokio::spawn(task));
                }
            }
            // The replicas found before keep serving; the name is tried again at the next refresh.
            Err(e) => rotation.send_modify(|r| {
                r.insert(name.clone(), Err(format!("cannot resolve: {e}")));
            }),
        }
        tokio::select! {
            () = tokio::time::sleep(DNS_REFRESH) => {}
            () = changes.closed() => break,
        }
    }
    for w in watchers.into_values() {
        w.abort();
    }
}
