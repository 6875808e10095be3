//! Action spaces and actions: what environments take, policies give and the wire carries.
use serde::{Deserialize, Serialize};

/// The action space shared by every task of a stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionSpace {
    /// `n` actions; modules output logits.
    Discrete { n: usize },
    /// A real vector of `dim` numbers; modules output the Gaussian mean.
    Continuous { dim: usize },
}

impl ActionSpace {
    /// Width of a module's output: the number of logits or the mean's dimension.
    pub fn output_size(&self) -> usize {
        match *self {
            ActionSpace::Discrete { n } => n,
            ActionSpace::Continuous { dim } => dim,
        }
    }

    /// Whether `action` belongs to this space: a discrete index below `n`, or `dim` finite
    /// numbers.
    pub fn contains(&self, action: &Action) -> bool {
        match (*self, action) {
            (ActionSpace::Discrete { n }, Action::Discrete(a)) => *a < n,
            (ActionSpace::Continuous { dim }, Action::Continuous(x)) => {
                x.len() == dim && x.iter().all(|v| v.is_finite())
            }
            _ => false,
        }
    }
}

/// One action, as an environment takes it.
#[derive(Clone, Debug, PartialEq)]
pub enum Action {
    /// An index below `n`.
    Discrete(usize),
    /// A real vector of the space's dimension.
    Continuous(Vec<f32>),
}
