//! Duration options. Each takes a plain number in the option's own unit, as its name says
//! (`--grace-period-secs 10`, `--remote-step-timeout-ms 500`), or a humantime duration such as
//! `500ms`, `2m` or `1h30m`. [`parse`] is the one parser; [`Dur`] carries the unit in its type, so
//! that flags, `PRRD_*` variables and TOML values (numbers or strings) all go through it.
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use serde::de::{self, Deserializer, Visitor};
use serde::{Deserialize, Serialize, Serializer};

use super::check::ConfigError;

/// A duration option whose plain numbers count units of `NANOS` nanoseconds; `NANOS == 0`: the
/// option has no unit of its own, and a plain number other than 0 is refused.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Dur<const NANOS: u64>(pub Duration);

/// An option in seconds (`*_secs`).
pub type Secs = Dur<1_000_000_000>;
/// An option in milliseconds (`*_ms`).
pub type Millis = Dur<1_000_000>;
/// An option in microseconds (`*_us`).
pub type Micros = Dur<1_000>;
/// An option that needs a unit (`30d`, `12h`); only `0` may stand alone.
pub type NeedsUnit = Dur<0>;

/// The one parser of duration options: `text` as a plain number of units of `unit_nanos`
/// nanoseconds (fractions allowed), else as a humantime duration. The error quotes `text`.
pub fn parse(text: &str, unit_nanos: u64) -> Result<Duration, String> {
    let t = text.trim();
    let plain = match unit_nanos {
        1_000_000_000 => "a number of seconds",
        1_000_000 => "a number of milliseconds",
        1_000 => "a number of microseconds",
        _ => "0",
    };
    let help = format!("{plain} or a duration such as 500ms, 2m, 1h30m, 30d");
    if let Ok(n) = t.parse::<u64>() {
        if unit_nanos == 0 && n != 0 {
            return Err(format!("`{text}` has no unit: give {help}"));
        }
        let nanos = u128::from(n) * u128::from(unit_nanos);
        let secs = u64::try_from(nanos / 1_000_000_000).map_err(|_| format!("`{text}` is too long"))?;
        return Ok(Duration::new(secs, (nanos % 1_000_000_000) as u32));
    }
    if let Ok(x) = t.parse::<f64>() {
        if unit_nanos == 0 && x != 0.0 {
            return Err(format!("`{text}` has no unit: give {help}"));
        }
        if x < 0.0 || !x.is_finite() {
            return Err(format!("`{text}` is not a duration: give {help}, at least 0"));
        }
        return Duration::try_from_secs_f64(x * unit_nanos as f64 / 1e9).map_err(|_| format!("`{text}` is too long"));
    }
    humantime::parse_duration(t).map_err(|e| format!("`{text}` is not a duration ({e}): give {help}"))
}

impl<const NANOS: u64> Dur<NANOS> {
    /// The duration in seconds, for components that take `f64` seconds.
    pub fn secs_f64(self) -> f64 {
        self.0.as_secs_f64()
    }

    /// The duration as a whole number of the option's unit, for components that take integers;
    /// a value between two units is refused, naming the option `name`.
    pub fn whole_units(self, name: &str) -> Result<u64, ConfigError> {
        let nanos = self.0.as_nanos();
        let unit = u128::from(NANOS.max(1));
        if !nanos.is_multiple_of(unit) {
            return Err(ConfigError(format!("{name} is {self}, not a whole number of its unit")));
        }
        u64::try_from(nanos / unit).map_err(|_| ConfigError(format!("{name} is {self}, too long")))
    }
}

impl<const NANOS: u64> fmt::Display for Dur<NANOS> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        humantime::format_duration(self.0).fmt(f)
    }
}

impl<const NANOS: u64> FromStr for Dur<NANOS> {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        parse(s, NANOS).map(Dur)
    }
}

impl<const NANOS: u64> Serialize for Dur<NANOS> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de, const NANOS: u64> Deserialize<'de> for Dur<NANOS> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(DurVisitor::<NANOS>)
    }
}

/// Reads a TOML number or string through [`parse`].
struct DurVisitor<const NANOS: u64>;

impl<const NANOS: u64> Visitor<'_> for DurVisitor<NANOS> {
    type Value = Dur<NANOS>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a number in the option's unit, or a duration string such as \"500ms\" or \"2m\"")
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
        v.parse().map_err(E::custom)
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
        self.visit_str(&v.to_string())
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
        self.visit_str(&v.to_string())
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Self::Value, E> {
        self.visit_str(&v.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_numbers_are_in_the_unit_and_humantime_works_everywhere() {
        let secs = |t: &str| t.parse::<Secs>().map(|d| d.0);
        assert_eq!(secs("10"), Ok(Duration::from_secs(10)));
        assert_eq!(secs("0.2"), Ok(Duration::from_millis(200)));
        assert_eq!(secs(" 2m "), Ok(Duration::from_secs(120)));
        assert_eq!(secs("1h30m"), Ok(Duration::from_secs(5400)));
        assert_eq!(secs("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!("500".parse::<Millis>().map(|d| d.0), Ok(Duration::from_millis(500)));
        assert_eq!("2s".parse::<Millis>().map(|d| d.0), Ok(Duration::from_secs(2)));
        assert_eq!("200".parse::<Micros>().map(|d| d.0), Ok(Duration::from_micros(200)));
        assert_eq!("30d".parse::<NeedsUnit>().map(|d| d.0), Ok(Duration::from_secs(30 * 86_400)));
        assert_eq!("0".parse::<NeedsUnit>().map(|d| d.0), Ok(Duration::ZERO));
        for bad in ["", "-1", "NaN", "inf", "1e400", "2x", "m", "1hh", "ten"] {
            let err = secs(bad).unwrap_err();
            assert!(err.contains(&format!("`{bad}`")) && err.contains("500ms"), "{bad}: {err}");
        }
        let err = "30".parse::<NeedsUnit>().unwrap_err();
        assert!(err.contains("no unit") && err.contains("30d"), "{err}");
    }

    #[test]
    fn whole_units_refuse_a_fraction_of_the_unit() {
        let ms: Millis = "2s".parse().unwrap();
        assert_eq!(ms.whole_units("remote_step_timeout_ms").unwrap(), 2000);
        let err = "1500us".parse::<Millis>().unwrap().whole_units("remote_step_timeout_ms").unwrap_err();
        assert!(err.0.contains("remote_step_timeout_ms is 1ms 500us"), "{}", err.0);
    }

    #[test]
    fn toml_numbers_and_strings_round_trip() {
        #[derive(Debug, PartialEq, Serialize, Deserialize)]
        struct T {
            a: Secs,
            b: Secs,
            c: Millis,
        }
        let t: T = toml::from_str("a = 1.5\nb = \"1h30m\"\nc = 250\n").unwrap();
        assert_eq!(
            (t.a.0, t.b.0, t.c.0),
            (Duration::from_millis(1500), Duration::from_secs(5400), Duration::from_millis(250))
        );
        let back: T = toml::from_str(&toml::to_string(&t).unwrap()).unwrap();
        assert_eq!(back, t);
        let err = toml::from_str::<T>("a = -1\nb = 1\nc = 1\n").unwrap_err().to_string();
        assert!(err.contains("`-1`") && err.contains("a = -1"), "{err}");
    }
}
