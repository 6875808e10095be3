//! `prr.v1` messages as JSON for `--json` output (field names as in the .proto files).
use prr_proto::v1 as pb;
use serde_json::{Value, json};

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

/// A distribution.
pub fn distribution(d: &pb::Distribution) -> Value {
    match &d.kind {
        Some(pb::distribution::Kind::Categorical(c)) => json!({ "categorical": { "logits": c.logits } }),
        Some(pb::distribution::Kind::Gaussian(g)) => json!({ "gaussian": { "mean": g.mean, "log_std": g.log_std } }),
        None => Value::Null,
    }
}

/// An action space.
pub fn action_space(s: &Option<pb::ActionSpace>) -> Value {
    match s.as_ref().and_then(|s| s.kind.as_ref()) {
        Some(pb::action_space::Kind::Discrete(d)) => json!({ "discrete": { "n": d.n } }),
        Some(pb::action_space::Kind::Continuous(c)) => json!({ "continuous": { "dim": c.dim } }),
        None => Value::Null,
    }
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

/// A model status after a registry change.
pub fn status(s: &pb::ModelStatus) -> Value {
    json!({
        "name": s.name,
        "latest_version": s.latest_version,
        "versions": s.versions,
        "loaded": s.loaded,
        "failures": s.failures.iter().map(|f| json!({ "version": f.version, "reason": f.reason })).collect::<Vec<_>>(),
    })
}

/// A model manifest.
pub fn manifest(m: &pb::GetModelResponse) -> Value {
    let p = m.provenance.clone().unwrap_or_default();
    let environments: serde_json::Map<String, Value> =
        p.environments.iter().map(|(k, e)| (k.clone(), json!({ "id": e.id, "params": e.params }))).collect();
    json!({
        "name": m.name,
        "version": m.version,
        "latest": m.latest,
        "path": m.path,
        "observation_size": m.observation_size,
        "action_space": action_space(&m.action_space),
        "module_order": m.module_order,
        "levels": m.levels.iter().map(|l| json!({
            "level": l.level,
            "modules": l.modules.iter().map(|md| json!({
                "id": md.id, "level": md.level, "index": md.index, "mask": md.mask,
                "hidden_sizes": md.hidden_sizes, "activation": md.activation,
                "parameter_count": md.parameter_count,
            })).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "tasks": m.tasks.iter().map(|t| json!({
            "name": t.name, "weights": t.weights, "normalised_weights": t.normalised_weights, "log_std": t.log_std,
        })).collect::<Vec<_>>(),
        "provenance": {
            "environments": environments,
            "episodes": p.episodes,
            "seeds": p.seeds,
            "hyperparameters": value(&p.hyperparameters),
            "git_revision": p.git_revision,
            "created_unix": p.created_unix,
            "notes": p.notes,
        },
    })
}
