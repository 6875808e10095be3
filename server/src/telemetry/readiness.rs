//! Whether the daemon is ready for traffic: grpc.health.v1 and `/readyz` report it, `/livez`
//! reports that the process serves at all.
use tokio::sync::watch;

/// Ready, or why not (loading the models, shutting down).
pub struct Readiness {
    state: watch::Sender<Option<String>>,
}

impl Readiness {
    /// Not ready yet, for `reason`.
    pub fn new(reason: &str) -> Self {
        Readiness { state: watch::Sender::new(Some(reason.to_string())) }
    }

    /// Ready from now on.
    pub fn set_ready(&self) {
        self.state.send_replace(None);
    }

    /// Not ready, for `reason`.
    pub fn set_not_ready(&self, reason: &str) {
        self.state.send_replace(Some(reason.to_string()));
    }

    /// Why it is not ready, or `None` when it is.
    pub fn reason(&self) -> Option<String> {
        self.state.borrow().clone()
    }

    /// A receiver that sees every change.
    pub fn subscribe(&self) -> watch::Receiver<Option<String>> {
        self.state.subscribe()
    }
}
