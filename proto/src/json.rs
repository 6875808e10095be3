//! `google.protobuf.Value` and `Struct` to and from JSON (`serde_json`), for the fields of
//! `prr.v1` that carry free-form JSON (hyperparameters). `Struct` holds only doubles: whole
//! numbers come back as JSON integers, so that they fill integer fields again.
use prost_types::value::Kind;
use prost_types::{ListValue, Struct, Value};
use serde_json::{Map, Number, Value as Json};

/// Doubles whose magnitude is below this and that have no fraction become JSON integers: every
/// such double is an exact integer (below 2^53).
pub const WHOLE_NUMBER_BOUND: f64 = 9.0e15;

/// A JSON value as a `google.protobuf.Value`.
pub fn to_value(v: &Json) -> Value {
    let kind = match v {
        Json::Null => Kind::NullValue(0),
        Json::Bool(b) => Kind::BoolValue(*b),
        Json::Number(n) => Kind::NumberValue(n.as_f64().unwrap_or(f64::NAN)),
        Json::String(s) => Kind::StringValue(s.clone()),
        Json::Array(a) => Kind::ListValue(ListValue { values: a.iter().map(to_value).collect() }),
        Json::Object(o) => Kind::StructValue(to_struct(o)),
    };
    Value { kind: Some(kind) }
}

/// A JSON object as a `google.protobuf.Struct`; the inverse of [`from_struct`].
pub fn to_struct(o: &Map<String, Json>) -> Struct {
    Struct { fields: o.iter().map(|(k, v)| (k.clone(), to_value(v))).collect() }
}

/// A `google.protobuf.Value` as JSON; a non-finite number is refused (JSON has none).
pub fn from_value(v: &Value) -> Result<Json, String> {
    Ok(match &v.kind {
        None | Some(Kind::NullValue(_)) => Json::Null,
        Some(Kind::BoolValue(b)) => Json::Bool(*b),
        Some(Kind::NumberValue(x)) if !x.is_finite() => return Err(format!("{x} is not a finite number")),
        Some(Kind::NumberValue(x)) if x.fract() == 0.0 && x.abs() < WHOLE_NUMBER_BOUND => {
            Json::Number(Number::from(*x as i64))
        }
        Some(Kind::NumberValue(x)) => Number::from_f64(*x).map_or(Json::Null, Json::Number),
        Some(Kind::StringValue(s)) => Json::String(s.clone()),
        Some(Kind::ListValue(l)) => Json::Array(l.values.iter().map(from_value).collect::<Result<_, _>>()?),
        Some(Kind::StructValue(s)) => Json::Object(from_struct(s)?),
    })
}

/// A `google.protobuf.Struct` as a JSON object; see [`from_value`]. An error names the field,
/// between backquotes (the caller's key: the server cuts what it quotes back).
pub fn from_struct(s: &Struct) -> Result<Map<String, Json>, String> {
    let mut out = Map::new();
    for (k, v) in &s.fields {
        out.insert(k.clone(), from_value(v).map_err(|e| format!("`{k}`: {e}"))?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn json_survives_a_round_trip_with_whole_numbers_as_integers() {
        let v = json!({ "a": 4, "b": 0.25, "c": [true, null, "x"], "d": { "e": -3 } });
        let Json::Object(o) = &v else { unreachable!() };
        let back = from_struct(&to_struct(o)).unwrap();
        assert_eq!(Json::Object(back), v);
        assert!(from_value(&to_value(&json!(4))).unwrap().is_i64());
        assert!(from_value(&to_value(&json!(1e16))).unwrap().is_f64(), "beyond the bound stays a double");
    }

    #[test]
    fn non_finite_numbers_are_refused_with_their_field() {
        let s = Struct { fields: [("gamma".to_string(), Value { kind: Some(Kind::NumberValue(f64::NAN)) })].into() };
        let e = from_struct(&s).unwrap_err();
        assert!(e.starts_with("`gamma`:") && e.contains("not a finite number"), "{e}");
    }
}
