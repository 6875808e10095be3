//! Generated gRPC code for `prr.v1` (being written).
