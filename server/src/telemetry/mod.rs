//! What the daemon tells its operators: Prometheus [`metrics`] and [`logging`].
pub mod logging;
pub mod metrics;
