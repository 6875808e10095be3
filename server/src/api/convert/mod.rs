//! Conversions between `prr.v1` messages and domain types, one file per service: `TryFrom` for
//! requests (checking what needs no model or job), `From` for answers. Engine and proto types
//! are both foreign here, so conversions between them are functions.
#[cfg(feature = "train")]
pub mod environments;
pub mod models;
pub mod policy;
#[cfg(feature = "train")]
pub mod training;

use crate::serving::error::{Error, Result};

/// A request field that must not be empty.
pub fn required(field: &str, value: String) -> Result<String> {
    if value.is_empty() { Err(Error::invalid(field, "is required")) } else { Ok(value) }
}
