//! Floats that may not be finite, in the job store's JSON: serde_json writes NaN and infinities
//! as `null` and cannot read `null` back as a float, so a diverged run's progress kept the store
//! from opening. These write them as the strings `"NaN"`, `"inf"` and `"-inf"`, and read numbers,
//! those strings, and the `null` that older stores hold (as NaN).
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A float as stored: a number, or a string for what JSON numbers cannot say.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum Stored {
    Number(f64),
    Text(String),
}

fn to_stored(x: f64) -> Stored {
    if x.is_finite() {
        Stored::Number(x)
    } else if x.is_nan() {
        Stored::Text("NaN".into())
    } else if x > 0.0 {
        Stored::Text("inf".into())
    } else {
        Stored::Text("-inf".into())
    }
}

fn from_stored<E: serde::de::Error>(s: Option<Stored>) -> Result<f64, E> {
    match s {
        None => Ok(f64::NAN),
        Some(Stored::Number(x)) => Ok(x),
        Some(Stored::Text(t)) => match t.as_str() {
            "NaN" => Ok(f64::NAN),
            "inf" => Ok(f64::INFINITY),
            "-inf" => Ok(f64::NEG_INFINITY),
            other => Err(E::custom(format!("`{other}` is not a number"))),
        },
    }
}

/// `#[serde(with = "finite::f64")]`.
pub(super) mod f64 {
    use super::*;

    pub(in super::super) fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        to_stored(*x).serialize(s)
    }

    pub(in super::super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        from_stored(Option::<Stored>::deserialize(d)?)
    }
}

/// `#[serde(with = "finite::f32")]`.
pub(super) mod f32 {
    use super::*;

    pub(in super::super) fn serialize<S: Serializer>(x: &f32, s: S) -> Result<S::Ok, S::Error> {
        to_stored(f64::from(*x)).serialize(s)
    }

    pub(in super::super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(from_stored::<D::Error>(Option::<Stored>::deserialize(d)?)? as f32)
    }
}

/// `#[serde(with = "finite::vec_f32")]`.
pub(super) mod vec_f32 {
    use super::*;

    pub(in super::super) fn serialize<S: Serializer>(xs: &[f32], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(xs.iter().map(|x| to_stored(f64::from(*x))))
    }

    pub(in super::super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        Vec::<Option<Stored>>::deserialize(d)?.into_iter().map(|s| from_stored(s).map(|x| x as f32)).collect()
    }
}
