//! What an evaluation plays: the options `prrd eval --dir` and `prrctl eval` share (flags with
//! the feature `clap`).

/// The environment and episodes of an evaluation of one task.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct Episodes {
    /// The environment [default: the one the model's provenance records for the task].
    #[cfg_attr(feature = "clap", arg(long))]
    pub env: Option<String>,
    /// Environment parameters, `name=value`, over those the provenance records; repeatable.
    #[cfg_attr(feature = "clap", arg(long = "param", value_name = "NAME=VALUE"))]
    pub params: Vec<String>,
    /// Episodes to play.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 100))]
    pub episodes: u64,
    /// Seed of the environments' resets (and of sampled actions).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 0))]
    pub seed: u64,
    /// Samples actions instead of taking the most likely one.
    #[cfg_attr(feature = "clap", arg(long))]
    pub sample: bool,
}
