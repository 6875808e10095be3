//! `prr.v1` messages as JSON for `--json` output, with the field names of the .proto files.
//! Whole messages (a manifest, a model status) go through prost-reflect's proto3 JSON mapping
//! ([`message`]); what stays written by hand has a shape of prrctl's own (an action as a bare
//! number or array, a job with its spec flattened and its state by name).
use std::sync::LazyLock;

use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};
use prr_proto::v1 as pb;
use serde_json::{Value, json};

/// The descriptors of `prr.v1`, as prr-proto exports them for reflection.
static POOL: LazyLock<Result<DescriptorPool, String>> =
    LazyLock::new(|| DescriptorPool::decode(prr_proto::FILE_DESCRIPTOR_SET).map_err(|e| e.to_string()));

/// `m`, the message `full_name` (e.g. `prr.v1.ModelStatus`), in proto3's JSON mapping with the
/// .proto field names, every field present (defaults too; an unset message is left out) and
/// 64-bit integers as numbers.
pub fn message<M: prost::Message>(full_name: &str, m: &M) -> anyhow::Result<Value> {
    let pool = POOL.as_ref().map_err(|e| anyhow::anyhow!("prr-proto's file descriptor set: {e}"))?;
    let desc =
        pool.get_message_by_name(full_name).ok_or_else(|| anyhow::anyhow!("no message {full_name} in prr.v1"))?;
    let mut dynamic = DynamicMessage::new(desc);
    dynamic.transcode_from(m)?;
    let options =
        SerializeOptions::new().use_proto_field_name(true).skip_default_fields(false).stringify_64_bit_integers(false);
    Ok(dynamic.serialize_with_options(serde_json::value::Serializer, &options)?)
}

/// An action: a number for a discrete one, an array for a continuous one.
pub fn action(a: &Option<pb::Action>) -> Value {
    match a.as_ref().and_then(|a| a.kind.as_ref()) {
        Some(pb::action::Kind::Discrete(i)) => json!(i),
        Some(pb::action::Kind::Continuous(c)) => json!(c.values),
        None => Value::Null,
    }
}

/// An action as text.
pub fn action_text(a: &Option<pb::Action>) -> String {
    match a.as_ref().and_then(|a| a.kind.as_ref()) {
        Some(pb::action::Kind::Discrete(i)) => i.to_string(),
        Some(pb::action::Kind::Continuous(c)) => format!("{:?}", c.values),
        None => "none".into(),
    }
}

/// A distribution: `{"categorical": {"logits": [..]}}` or `{"gaussian": {"mean": [..], "log_std": [..]}}`.
pub fn distribution(d: &pb::Distribution) -> anyhow::Result<Value> {
    message("prr.v1.Distribution", d)
}

/// An action space as text.
pub fn action_space_text(s: &Option<pb::ActionSpace>) -> String {
    match s.as_ref().and_then(|s| s.kind.as_ref()) {
        Some(pb::action_space::Kind::Discrete(d)) => format!("discrete({})", d.n),
        Some(pb::action_space::Kind::Continuous(c)) => format!("continuous({})", c.dim),
        None => "unknown".into(),
    }
}

/// A `google.protobuf.Value` as JSON (`null` for none, or for one that holds a non-finite number).
pub fn value(v: &Option<prost_types::Value>) -> Value {
    v.as_ref().and_then(|v| prr_proto::json::from_value(v).ok()).unwrap_or(Value::Null)
}

/// A model manifest. Its hyperparameters' whole numbers are JSON integers ([`value`]), as the
/// typed hyperparameters they fill again; the mapping would write them as doubles (`4.0`).
pub fn manifest(m: &pb::GetModelResponse) -> anyhow::Result<Value> {
    let mut v = message("prr.v1.GetModelResponse", m)?;
    if let Some(p) = &m.provenance {
        v["provenance"]["hyperparameters"] = value(&p.hyperparameters);
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The field names and shapes that `--json` readers (the tests, scripts) rely on.
    #[test]
    fn messages_keep_the_proto_field_names_and_numbers() {
        let hyperparameters = prr_proto::json::to_value(&json!({ "epochs": 4, "gamma": 0.99 }));
        let m = pb::GetModelResponse {
            name: "m".into(),
            version: 2,
            latest: true,
            observation_size: 27,
            action_space: Some(pb::ActionSpace {
                kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 4 })),
            }),
            levels: vec![pb::Level {
                level: 0,
                modules: vec![pb::Module {
                    id: "L0".into(),
                    mask: vec!["key1".into()],
                    parameter_count: 6_000_000_000,
                    ..Default::default()
                }],
            }],
            tasks: vec![pb::Task { name: "key1".into(), weights: vec![0.5], ..Default::default() }],
            provenance: Some(pb::Provenance {
                hyperparameters: Some(hyperparameters),
                created_unix: 1_700_000_000,
                ..Default::default()
            }),
            ..Default::default()
        };
        let v = manifest(&m).unwrap();
        assert_eq!(v["action_space"], json!({ "discrete": { "n": 4 } }));
        assert_eq!((v["latest"].clone(), v["observation_size"].clone()), (json!(true), json!(27)));
        let module = &v["levels"][0]["modules"][0];
        assert_eq!((module["id"].clone(), module["mask"].clone()), (json!("L0"), json!(["key1"])));
        // A 64-bit integer stays a number, and a default one is present.
        assert_eq!((module["parameter_count"].clone(), module["index"].clone()), (json!(6_000_000_000u64), json!(0)));
        assert_eq!((v["tasks"][0]["name"].clone(), v["tasks"][0]["weights"].clone()), (json!("key1"), json!([0.5])));
        assert_eq!(v["tasks"][0]["normalised_weights"], json!([]));
        assert_eq!(v["provenance"]["created_unix"], json!(1_700_000_000u64));
        assert!(v["provenance"]["hyperparameters"]["epochs"].is_i64(), "{v}");
        assert_eq!(v["provenance"]["hyperparameters"]["gamma"], json!(0.99));
        let s = pb::ModelStatus {
            name: "m".into(),
            latest_version: 2,
            versions: vec![1, 2],
            loaded: vec![2],
            failures: vec![pb::LoadFailure { version: 1, reason: "bad".into() }],
        };
        let v = message("prr.v1.ModelStatus", &s).unwrap();
        assert_eq!(
            v,
            json!({ "name": "m", "latest_version": 2, "versions": [1, 2], "loaded": [2],
                    "failures": [{ "version": 1, "reason": "bad" }] })
        );
        let d = pb::Distribution {
            kind: Some(pb::distribution::Kind::Gaussian(pb::Gaussian { mean: vec![0.5], log_std: vec![-1.0] })),
        };
        assert_eq!(distribution(&d).unwrap(), json!({ "gaussian": { "mean": [0.5], "log_std": [-1.0] } }));
        assert!(message("prr.v1.NoSuchMessage", &s).is_err());
    }
}
