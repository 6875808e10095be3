//! A job's PPO hyperparameters: resolved at submission (the defaults of its action space with
//! its overrides) and stored with the job, so that it resumes with what it started with even
//! when a later prrd has other defaults. A job stored by a prrd before they were stored resumes
//! with whichever of today's and earlier releases' defaults its checkpoint was taken with.
use prr_engine::ppo::{self, PpoConfig};
use prr_engine::space::ActionSpace;

/// Where the resolved hyperparameters are stored in a job's spec (named in errors).
pub const STORED_FIELD: &str = "ppo";

/// The defaults of [`PpoConfig`] for `space` ([`PpoConfig::defaults_for`]: CleanRL's
/// continuous ones for a continuous space; the discrete ones when `space` is `None`, which only
/// the first check of a submission's field names passes: a validated job always knows its
/// space, a remote environment's from its parameters or, on a transfer, from the base model,
/// written into the spec by `remote_spaces`) with `overrides` applied; names the bad field.
pub fn ppo_config(
    overrides: &serde_json::Map<String, serde_json::Value>,
    space: Option<ActionSpace>,
) -> Result<PpoConfig, String> {
    with_overrides(space.map_or_else(PpoConfig::default, PpoConfig::defaults_for), overrides)
}

/// `defaults` with `overrides` applied, checked.
fn with_overrides(
    defaults: PpoConfig,
    overrides: &serde_json::Map<String, serde_json::Value>,
) -> Result<PpoConfig, String> {
    let mut base = match serde_json::to_value(defaults) {
        Ok(serde_json::Value::Object(o)) => o,
        _ => return Err("the default hyperparameters do not serialise".into()),
    };
    for (k, v) in overrides {
        if !base.contains_key(k) && !PpoConfig::UNSET_FIELDS.contains(&k.as_str()) {
            let known: Vec<&str> = base.keys().map(String::as_str).chain(PpoConfig::UNSET_FIELDS).collect();
            return Err(format!("{k}: unknown hyperparameter; known: {}", known.join(", ")));
        }
        base.insert(k.clone(), v.clone());
    }
    let cfg: PpoConfig = serde_json::from_value(serde_json::Value::Object(base)).map_err(|e| e.to_string())?;
    checked(cfg)
}

fn checked(cfg: PpoConfig) -> Result<PpoConfig, String> {
    cfg.validate().map_err(|e| match e {
        prr_engine::Error::InvalidParameter { name, reason } => format!("{name}: {reason}"),
        other => other.to_string(),
    })?;
    Ok(cfg)
}

/// The stored form of resolved hyperparameters.
pub fn to_stored(cfg: &PpoConfig) -> Result<serde_json::Value, String> {
    serde_json::to_value(cfg).map_err(|e| format!("the hyperparameters do not serialise: {e}"))
}

/// Resolved hyperparameters as stored with a job: every field of [`PpoConfig`] (a field missing
/// would silently take today's default), within the engine's bounds.
pub fn from_stored(stored: &serde_json::Value) -> Result<PpoConfig, String> {
    let corrupt = |reason: String| format!("the hyperparameters stored with the job (`{STORED_FIELD}`) {reason}");
    let serde_json::Value::Object(fields) = stored else {
        return Err(corrupt(format!("are not an object: {stored}")));
    };
    let cfg: PpoConfig = serde_json::from_value(stored.clone()).map_err(|e| corrupt(format!("do not read: {e}")))?;
    // Every field the configuration writes must have been there (fields left out of the JSON
    // at their neutral value read back as that value).
    if let serde_json::Value::Object(written) = to_stored(&cfg)?
        && let Some(missing) = written.keys().find(|k| !fields.contains_key(*k))
    {
        return Err(corrupt(format!("lack the field `{missing}`")));
    }
    checked(cfg).map_err(|e| corrupt(format!("are out of bounds: {e}")))
}

/// The hyperparameters of a job stored without them: `overrides` on today's defaults for
/// `space`, or, when `resume` (the checkpoint it resumes from) was taken with other ones, on the
/// earlier defaults ([`PpoConfig::earlier_defaults_for`]) it was taken with; refused, saying
/// so, when it was taken with none of them.
pub fn for_unstored(
    overrides: &serde_json::Map<String, serde_json::Value>,
    space: Option<ActionSpace>,
    resume: Option<&ppo::Checkpoint>,
) -> Result<PpoConfig, String> {
    let today = ppo_config(overrides, space)?;
    let Some(checkpoint) = resume.filter(|c| !c.was_taken_with(&today)) else { return Ok(today) };
    let space = space.unwrap_or(ActionSpace::Discrete { n: 2 });
    for earlier in PpoConfig::earlier_defaults_for(space) {
        if let Ok(cfg) = with_overrides(earlier, overrides)
            && checkpoint.was_taken_with(&cfg)
        {
            return Ok(cfg);
        }
    }
    Err(format!(
        "the job was stored by an older prrd without its resolved hyperparameters (`{STORED_FIELD}`), and its \
         checkpoint was taken with hyperparameters that are neither today's defaults nor those of an earlier \
         release with the job's overrides: it cannot resume; submit it again"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_are_checked_by_name_and_value() {
        let mut o = serde_json::Map::new();
        o.insert("num_envs".into(), serde_json::json!(4));
        assert_eq!(ppo_config(&o, None).unwrap().num_envs, 4);
        o.insert("learning_rat".into(), serde_json::json!(0.1));
        assert!(ppo_config(&o, None).unwrap_err().starts_with("learning_rat: unknown"));
        let mut o = serde_json::Map::new();
        o.insert("gamma".into(), serde_json::json!(2.0));
        assert!(ppo_config(&o, None).unwrap_err().starts_with("gamma:"));
    }

    #[test]
    fn continuous_jobs_start_from_the_continuous_defaults_and_may_set_the_normalisers() {
        let continuous = Some(ActionSpace::Continuous { dim: 1 });
        let discrete = Some(ActionSpace::Discrete { n: 2 });
        let mut o = serde_json::Map::new();
        assert_eq!(ppo_config(&o, continuous).unwrap(), PpoConfig::continuous());
        assert_eq!(ppo_config(&o, discrete).unwrap(), PpoConfig::default());
        o.insert("scale_rewards".into(), serde_json::json!(false));
        o.insert("normalize_observations".into(), serde_json::json!(true));
        let cfg = ppo_config(&o, discrete).unwrap();
        assert_eq!((cfg.scale_rewards, cfg.normalize_observations), (Some(false), Some(true)));
        o.insert("normalize_observations".into(), serde_json::json!(3));
        assert!(ppo_config(&o, discrete).unwrap_err().contains("invalid type"));
    }

    #[test]
    fn stored_hyperparameters_round_trip_and_a_corrupt_form_is_refused_naming_the_field() {
        let cfg = PpoConfig { learning_rate: 7e-4, entropy_anneal: 0.0, ..PpoConfig::default() };
        assert_eq!(from_stored(&to_stored(&cfg).unwrap()).unwrap(), cfg);
        let mut missing = to_stored(&cfg).unwrap();
        missing.as_object_mut().unwrap().remove("gamma");
        let mut out_of_bounds = to_stored(&cfg).unwrap();
        out_of_bounds["learning_rate"] = serde_json::json!(5.0);
        let mut wrong_type = to_stored(&cfg).unwrap();
        wrong_type["epochs"] = serde_json::json!("four");
        let cases = [
            (serde_json::json!("x"), "not an object"),
            (missing, "lack the field `gamma`"),
            (out_of_bounds, "out of bounds: learning_rate"),
            (wrong_type, "do not read"),
        ];
        for (stored, reason) in cases {
            let e = from_stored(&stored).unwrap_err();
            assert!(e.contains("(`ppo`)") && e.contains(reason), "{stored}: {e}");
        }
    }
}
