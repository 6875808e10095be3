//! Remote environments: what one environment instance of a game reports for one step.

/// What one instance did with its action, as Gymnasium's vector environments with autoreset
/// report it (`prr.v1.InstanceStep`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct InstanceStep {
    /// The next observation; when the episode ended, the first of the next one.
    pub observation: Vec<f32>,
    /// The reward.
    pub reward: f32,
    /// The episode ended in a terminal state.
    pub terminated: bool,
    /// The episode was cut off (a time limit).
    pub truncated: bool,
    /// Where the episode was cut off (required when `truncated`).
    pub final_observation: Vec<f32>,
}
