//! What a run's setup must hold before it starts.
use super::{Budget, EnvBatch, MAX_RUN_BYTES, Setup};
use crate::error::{Error, Result};

/// What a setup must hold whatever the environments.
pub(super) fn check_setup(setup: &Setup) -> Result<()> {
    setup.config.validate()?;
    if setup.tasks.is_empty() {
        return Err(Error::param("tasks", "at least one task is needed"));
    }
    if matches!(setup.budget, Budget::Episodes(0) | Budget::Steps(0)) {
        return Err(Error::param("budget", "must be at least 1"));
    }
    let n_modules = setup.frozen.len() + usize::from(setup.trainable.is_some());
    if n_modules == 0 || setup.weights.len() != n_modules {
        return Err(Error::param("weights", format!("{} weights for {n_modules} modules", setup.weights.len())));
    }
    Ok(())
}

/// The modules and the environments must agree on the spaces.
pub(super) fn check_spaces(setup: &Setup, envs: &dyn EnvBatch) -> Result<()> {
    if envs.fixed_size() && envs.num_envs() != setup.config.num_envs {
        let reason =
            format!("{} environments where the hyperparameters say {}", envs.num_envs(), setup.config.num_envs);
        return Err(Error::param("num_envs", reason));
    }
    let (obs_size, width) = (envs.observation_size(), envs.action_space().output_size());
    let n_modules = setup.frozen.len() + usize::from(setup.trainable.is_some());
    let bytes = setup.config.memory_estimate_bytes(obs_size, width, n_modules);
    if bytes > MAX_RUN_BYTES {
        let reason = format!(
            "a run of these hyperparameters needs about {} MiB; at most {} MiB",
            bytes >> 20,
            MAX_RUN_BYTES >> 20
        );
        return Err(Error::param("config", reason));
    }
    for m in setup.frozen.iter().chain(&setup.trainable) {
        if m.input_size() != obs_size || m.output_size() != width {
            return Err(Error::FailedPrecondition(format!(
                "a module maps {} -> {}, the environment needs {obs_size} -> {width}",
                m.input_size(),
                m.output_size(),
            )));
        }
    }
    Ok(())
}
