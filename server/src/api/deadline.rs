//! The `grpc-timeout` of a call as a deadline.
//!
//! tonic's server answers a call whose `grpc-timeout` runs out with CANCELLED, and tonic's client
//! gives up by itself at the same moment, also with CANCELLED. The daemon answers
//! DEADLINE_EXCEEDED instead, so its own deadline falls a little before theirs (see [`margin`]):
//! the client's clock started before the request reached us anyway.
use std::time::{Duration, Instant};

use tonic::metadata::MetadataMap;

/// How much earlier than the `grpc-timeout` the daemon's deadline falls: 5% of it, between 2 ms
/// (tokio's timers tick in milliseconds) and 100 ms.
pub fn margin(timeout: Duration) -> Duration {
    (timeout / 20).clamp(Duration::from_millis(2), Duration::from_millis(100))
}

/// The deadline of a call, from its `grpc-timeout` header (none if absent or malformed).
pub fn of(metadata: &MetadataMap) -> Option<Instant> {
    let now = Instant::now();
    let timeout = parse(metadata.get("grpc-timeout")?.to_str().ok()?)?;
    Some(now + timeout.saturating_sub(margin(timeout)))
}

/// Parses a `grpc-timeout` value: up to 8 digits and a unit among `H M S m u n`.
pub fn parse(value: &str) -> Option<Duration> {
    if value.len() < 2 || value.len() > 9 {
        return None;
    }
    let (digits, unit) = value.split_at(value.len() - 1);
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_spec_units() {
        assert_eq!(parse("5S"), Some(Duration::from_secs(5)));
        assert_eq!(parse("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse("99999999u"), Some(Duration::from_micros(99_999_999)));
        assert_eq!(parse("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse("123456789S"), None);
        assert_eq!(parse("5x"), None);
        assert_eq!(parse("S"), None);
        assert_eq!(parse("-5S"), None);
    }
}
