//! Remote environments: a game outside the process steps the environment and supplies the
//! experience (the daemon's `prr.v1.Environments`). The engine only knows the spec: its name and
//! its spaces; the batch that steps it is handed to a run through [`Hooks::envs`](crate::ppo::Hooks).
use std::collections::BTreeMap;

use super::{EnvSpec, check_param_names, parse_param};
use crate::error::{Error, Result};
use crate::space::ActionSpace;

/// The id of a remote environment's spec.
pub const ID: &str = "remote";

/// The parameters a remote spec takes.
pub const PARAMS: &[&str] = &["name", "observation_size", "actions", "action_dim"];

/// The largest observation a remote environment may have.
pub const MAX_OBSERVATION_SIZE: usize = 1 << 16;
/// The largest action space (discrete actions or continuous dimensions).
pub const MAX_ACTIONS: usize = 1 << 12;

/// A remote environment as a job names it: `name`, and its spaces when they are given.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RemoteSpec {
    /// The name games attach to (`remote:NAME`).
    pub name: String,
    /// The observation size, if given.
    pub observation_size: Option<usize>,
    /// The action space, if given.
    pub action_space: Option<ActionSpace>,
}

impl RemoteSpec {
    /// Reads and checks the parameters of a remote spec (`name` required; `observation_size`
    /// and one of `actions` or `action_dim`, each optional here, within their bounds).
    pub fn from_params(p: &BTreeMap<String, String>) -> Result<Self> {
        check_param_names(p, PARAMS)?;
        let name = p.get("name").cloned().unwrap_or_default();
        if name.is_empty() {
            return Err(Error::param("name", "a remote environment needs a name (`remote:NAME`)"));
        }
        crate::artifact::validate_name(&name)
            .map_err(|e| Error::param("name", e.replace("model name", "remote environment name")))?;
        let observation_size = parse_param::<usize>(p, "observation_size")?;
        if let Some(o) = observation_size
            && !(1..=MAX_OBSERVATION_SIZE).contains(&o)
        {
            return Err(Error::param("observation_size", format!("must be in 1..={MAX_OBSERVATION_SIZE}, got {o}")));
        }
        let actions = parse_param::<usize>(p, "actions")?;
        let dim = parse_param::<usize>(p, "action_dim")?;
        let action_space = match (actions, dim) {
            (Some(_), Some(_)) => return Err(Error::param("action_dim", "give `actions` or `action_dim`, not both")),
            (Some(n), None) => Some(ActionSpace::Discrete { n }),
            (None, Some(dim)) => Some(ActionSpace::Continuous { dim }),
            (None, None) => None,
        };
        if let Some(a) = action_space
            && !(1..=MAX_ACTIONS).contains(&a.output_size())
        {
            let field = if matches!(a, ActionSpace::Discrete { .. }) { "actions" } else { "action_dim" };
            return Err(Error::param(field, format!("must be in 1..={MAX_ACTIONS}, got {}", a.output_size())));
        }
        Ok(RemoteSpec { name, observation_size, action_space })
    }

    /// Both spaces, or [`Error::InvalidParameter`] naming the one missing.
    pub fn spaces(&self) -> Result<(usize, ActionSpace)> {
        let o = self.observation_size.ok_or_else(|| {
            Error::param("observation_size", "a remote environment trained from nothing needs its observation size")
        })?;
        let a = self.action_space.ok_or_else(|| {
            Error::param(
                "actions",
                "a remote environment trained from nothing needs `actions` (discrete) or `action_dim`",
            )
        })?;
        Ok((o, a))
    }

    /// The spec with these spaces written into its parameters.
    pub fn with_spaces(&self, observation_size: usize, action_space: ActionSpace) -> EnvSpec {
        let spec = EnvSpec::new(ID).with("name", &self.name).with("observation_size", observation_size);
        match action_space {
            ActionSpace::Discrete { n } => spec.with("actions", n),
            ActionSpace::Continuous { dim } => spec.with("action_dim", dim),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_are_checked() {
        let spec = EnvSpec::new(ID).with("name", "duel").with("observation_size", 4).with("actions", 2);
        let r = RemoteSpec::from_params(&spec.params).unwrap();
        assert_eq!(r.spaces().unwrap(), (4, ActionSpace::Discrete { n: 2 }));
        assert_eq!(r.with_spaces(4, ActionSpace::Discrete { n: 2 }), spec);
        assert_eq!(spec.spaces().unwrap(), (4, ActionSpace::Discrete { n: 2 }));
        let named = |e: Error| match e {
            Error::InvalidParameter { name, .. } => name,
            other => panic!("{other:?}"),
        };
        assert_eq!(named(RemoteSpec::from_params(&EnvSpec::new(ID).params).unwrap_err()), "name");
        assert_eq!(named(RemoteSpec::from_params(&EnvSpec::new(ID).with("name", "A b").params).unwrap_err()), "name");
        let both = EnvSpec::new(ID).with("name", "x").with("actions", 2).with("action_dim", 1);
        assert_eq!(named(RemoteSpec::from_params(&both.params).unwrap_err()), "action_dim");
        let zero = EnvSpec::new(ID).with("name", "x").with("observation_size", 0);
        assert_eq!(named(RemoteSpec::from_params(&zero.params).unwrap_err()), "observation_size");
        let bare = RemoteSpec::from_params(&EnvSpec::new(ID).with("name", "x").params).unwrap();
        assert_eq!(named(bare.spaces().unwrap_err()), "observation_size");
        assert!(matches!(EnvSpec::new(ID).with("name", "x").make(), Err(Error::FailedPrecondition(_))));
    }
}
