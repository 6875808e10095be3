//! What the daemon tells its operators: Prometheus [`metrics`], [`logging`], and its
//! [`readiness`].
pub mod logging;
pub mod metrics;
pub mod readiness;
