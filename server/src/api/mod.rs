//! The gRPC surface: thin service handlers ([`policy`], [`models`], [`training`],
//! [`environments`]), the message
//! conversions ([`convert`]), the one mapping of errors to statuses ([`status`]), the call
//! [`layer`] with the token check ([`auth`]), deadlines, TLS and the [`transport`] limits.
pub mod auth;
pub mod convert;
pub mod deadline;
#[cfg(feature = "train")]
pub mod environments;
pub mod layer;
pub mod models;
pub mod policy;
pub mod status;
pub mod tls;
#[cfg(feature = "train")]
pub mod training;
pub mod transport;
