//! What games send, checked against what the job expects; every refusal names the field.
use super::{Error, InstanceStep, Reset, Result, StepReply};

/// `values` must be `want` finite numbers; `what` says whose.
fn numbers(field: &str, values: &[f32], want: usize, what: &str) -> Result<()> {
    if values.len() != want {
        return Err(Error::invalid(field, format!("{} numbers where {what} {want}", values.len())));
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(Error::invalid(format!("{field}[{i}]"), format!("{} is not a finite number", values[i]))),
        None => Ok(()),
    }
}

/// A `Reset` of `instances` observations of `observation_size`.
pub(super) fn reset(r: &Reset, instances: usize, observation_size: usize) -> Result<()> {
    let what = format!("{instances} instances of the job's observation_size {observation_size} make");
    numbers("reset.observations", &r.observations, instances * observation_size, &what)
}

/// A `StepBatch` answering batch `batch` of a game with `instances` instances.
pub(super) fn step_reply(r: &StepReply, batch: u64, instances: usize, observation_size: usize) -> Result<()> {
    if r.batch != batch {
        return Err(Error::invalid("batch", format!("{} where the daemon's last ActionBatch is {batch}", r.batch)));
    }
    if r.steps.len() != instances {
        return Err(Error::invalid(
            "steps",
            format!("{} instance steps where the game attached {instances} instances", r.steps.len()),
        ));
    }
    for (i, s) in r.steps.iter().enumerate() {
        instance_step(i, s, observation_size)?;
    }
    Ok(())
}

fn instance_step(i: usize, s: &InstanceStep, observation_size: usize) -> Result<()> {
    let size = "the job's observation_size is";
    numbers(&format!("steps[{i}].observation"), &s.observation, observation_size, size)?;
    if !s.reward.is_finite() {
        return Err(Error::invalid(format!("steps[{i}].reward"), format!("{} is not a finite number", s.reward)));
    }
    if s.truncated && !s.terminated {
        let field = format!("steps[{i}].final_observation");
        if s.final_observation.is_empty() {
            return Err(Error::invalid(field, "is required when `truncated` is set"));
        }
        numbers(&field, &s.final_observation, observation_size, size)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(obs: Vec<f32>) -> InstanceStep {
        InstanceStep { observation: obs, reward: 1.0, ..InstanceStep::default() }
    }

    fn field(e: Error) -> String {
        match e {
            Error::InvalidArgument { field, reason } => format!("{field}: {reason}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn replies_are_checked_field_by_field() {
        let ok = StepReply { batch: 3, steps: vec![step(vec![0.0; 4]), step(vec![1.0; 4])] };
        assert_eq!(step_reply(&ok, 3, 2, 4), Ok(()));
        assert!(field(step_reply(&ok, 4, 2, 4).unwrap_err()).starts_with("batch: 3 where"));
        assert!(field(step_reply(&ok, 3, 3, 4).unwrap_err()).starts_with("steps: 2 instance steps"));
        let mut bad = ok.clone();
        bad.steps[1].observation = vec![0.0; 5];
        let msg = field(step_reply(&bad, 3, 2, 4).unwrap_err());
        assert_eq!(msg, "steps[1].observation: 5 numbers where the job's observation_size is 4");
        bad.steps[1].observation = vec![0.0, f32::NAN, 0.0, 0.0];
        assert_eq!(
            field(step_reply(&bad, 3, 2, 4).unwrap_err()),
            "steps[1].observation[1]: NaN is not a finite number"
        );
        let mut bad = ok.clone();
        bad.steps[0].reward = f32::INFINITY;
        assert!(field(step_reply(&bad, 3, 2, 4).unwrap_err()).starts_with("steps[0].reward"));
        let mut bad = ok.clone();
        bad.steps[0].truncated = true;
        assert!(field(step_reply(&bad, 3, 2, 4).unwrap_err()).contains("steps[0].final_observation: is required"));
        bad.steps[0].final_observation = vec![0.0; 4];
        assert_eq!(step_reply(&bad, 3, 2, 4), Ok(()));
        assert_eq!(reset(&Reset { observations: vec![0.0; 8] }, 2, 4), Ok(()));
        assert!(
            field(reset(&Reset { observations: vec![0.0; 7] }, 2, 4).unwrap_err()).starts_with("reset.observations")
        );
    }
}
