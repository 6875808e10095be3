//! `NAME=VALUE` parameters, as command lines give environment parameters and hyperparameters.
use std::fmt;

/// A `NAME=VALUE` argument that is not one, with the flag that gave it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamError {
    /// The flag, e.g. `--param`.
    pub flag: String,
    /// The argument as given.
    pub arg: String,
    /// Why it was refused.
    pub reason: &'static str,
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} `{}`: {}", self.flag, self.arg, self.reason)
    }
}

impl std::error::Error for ParamError {}

/// Splits `arg` of `flag` at its first `=`: `keys=3` is (`keys`, `3`); the value may be empty
/// or hold `=`, the name may not be empty.
pub fn name_value<'a>(flag: &str, arg: &'a str) -> Result<(&'a str, &'a str), ParamError> {
    let error = |reason| ParamError { flag: flag.to_string(), arg: arg.to_string(), reason };
    match arg.split_once('=') {
        None => Err(error("expected NAME=VALUE")),
        Some(("", _)) => Err(error("expected NAME=VALUE; the name is empty")),
        Some(pair) => Ok(pair),
    }
}

/// Every argument of `flag` split by [`name_value`], in order.
pub fn name_values<S: AsRef<str>>(flag: &str, args: &[S]) -> Result<Vec<(String, String)>, ParamError> {
    args.iter().map(|a| name_value(flag, a.as_ref()).map(|(k, v)| (k.to_string(), v.to_string()))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_at_the_first_equals_sign_and_names_the_flag_when_it_refuses() {
        assert_eq!(name_value("--param", "keys=3"), Ok(("keys", "3")));
        assert_eq!(name_value("--param", "note=a=b"), Ok(("note", "a=b")));
        assert_eq!(name_value("--param", "empty="), Ok(("empty", "")));
        let e = name_value("--hp", "gamma").unwrap_err();
        assert_eq!(e.to_string(), "--hp `gamma`: expected NAME=VALUE");
        assert!(name_value("--param", "=3").unwrap_err().to_string().contains("the name is empty"));
        let all = name_values("--param", &["a=1", "b=2"]).unwrap();
        assert_eq!(all, [("a".to_string(), "1".to_string()), ("b".to_string(), "2".to_string())]);
        assert_eq!(name_values("--param", &["a=1", "b"]).unwrap_err().arg, "b");
    }
}
