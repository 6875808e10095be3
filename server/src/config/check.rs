//! [`ConfigError`] and the checks that every component's configuration shares. A leaf module:
//! components check their own options with it, and `config` assembles them.

/// Default largest gRPC message, in bytes, that the daemon decodes or sends (16 MiB); remote
/// environments bound their messages by it too.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 << 20;

/// A configuration that cannot be used; `prrd` exits with code 64 on it.
#[derive(Debug, thiserror::Error)]
#[error("configuration: {0}")]
pub struct ConfigError(pub String);

/// A count that must be at least 1; `default` when not given.
pub fn positive(name: &str, v: Option<usize>, default: usize) -> Result<usize, ConfigError> {
    match v {
        Some(0) => Err(ConfigError(format!("{name} must be at least 1"))),
        Some(n) => Ok(n),
        None => Ok(default),
    }
}

/// A duration option such as `30d`, `12h`, `90m` or `45s` (a number, fractions allowed, and a
/// unit); `0` (with or without a unit) is `None`, for options where 0 means "never".
pub fn duration_or_never(name: &str, text: &str) -> Result<Option<std::time::Duration>, ConfigError> {
    let bad = || ConfigError(format!("{name} is `{text}`: must be a duration such as 30d, 12h, 90m or 45s, or 0"));
    let t = text.trim();
    let (number, unit) = t.split_at(t.find(|c: char| c.is_ascii_alphabetic()).unwrap_or(t.len()));
    let seconds = match unit {
        "s" => 1.0,
        "m" => 60.0,
        "h" => 3600.0,
        "d" => 86_400.0,
        "" if number.parse::<f64>().is_ok_and(|x| x == 0.0) => 1.0,
        _ => return Err(bad()),
    };
    let x: f64 = number.parse().map_err(|_| bad())?;
    if x == 0.0 {
        return Ok(None);
    }
    std::time::Duration::try_from_secs_f64(x * seconds).map(Some).map_err(|_| bad())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn durations_take_a_unit_and_zero_is_never() {
        let d = |t: &str| duration_or_never("job_retention", t);
        assert_eq!(d("30d").unwrap(), Some(Duration::from_secs(30 * 86_400)));
        assert_eq!(d("12h").unwrap(), Some(Duration::from_secs(12 * 3600)));
        assert_eq!(d("1.5m").unwrap(), Some(Duration::from_secs(90)));
        assert_eq!(d(" 45s ").unwrap(), Some(Duration::from_secs(45)));
        assert_eq!((d("0").unwrap(), d("0d").unwrap()), (None, None));
        for bad in ["", "30", "d", "-1h", "1w", "1e400s", "NaNs", "1 h", "1hh"] {
            let err = d(bad).unwrap_err().0;
            assert!(err.contains("job_retention") && err.contains("30d"), "{bad}: {err}");
        }
    }
}
