//! The gRPC surface: thin service handlers, message conversions, deadlines and the call layer.
pub mod convert;
pub mod deadline;
pub mod layer;
pub mod models;
pub mod policy;
pub mod training;
