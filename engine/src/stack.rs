//! The PRR model (paper section 3.1): modules in levels, each with a mask (the tasks it was
//! trained on), and per task a weight vector that sums the module outputs,
//! `out = sum_k w_hat_k a_k` with `w_hat = w / ||w||_1` and every `w_k` in [0, 1].
use rand::Rng as _;
use serde::{Deserialize, Serialize};

use crate::env::Rng;
use crate::error::{Error, Result};
use crate::mlp::{Mlp, Scratch, standard_normal};
use crate::space::{Action, ActionSpace};

/// One module `L_ij`: an MLP from the state to one component of the action.
#[doc(alias = "module")]
#[doc(alias = "residual")]
#[doc(alias = "level")]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Module {
    /// Its level: 0 for `L0`, 1 for `L1.j`, ...
    pub level: u32,
    /// `L0`, `L1.1`, `L1.2`, ...
    pub id: String,
    /// The mask: names of the tasks this module was trained on.
    pub mask: Vec<String>,
    /// Its parameters.
    pub mlp: Mlp,
}

/// A task the stack can act for, with its own weight vector.
#[doc(alias = "task")]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Task {
    /// The task's name, e.g. `key1`.
    pub name: String,
    /// The weight vector `w`, one entry per module in module order, each in [0, 1]
    /// (not normalised; modules added after the task was trained have 0).
    #[doc(alias = "weight vector")]
    pub weights: Vec<f32>,
    /// Per-dimension log standard deviation, for continuous action spaces only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_std: Option<Vec<f32>>,
}

/// A PRR stack: modules in levels and the tasks they serve.
#[doc(alias = "PRR")]
#[doc(alias = "policy residual representation")]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stack {
    /// Length of the observation vector.
    pub observation_size: usize,
    /// The shared action space.
    pub action_space: ActionSpace,
    /// Modules in training order (coarse to fine).
    pub modules: Vec<Module>,
    /// Tasks in the order they were learned.
    pub tasks: Vec<Task>,
}

/// The normalised weight vector `w_hat = w / sum(w)`, the paper's `normalize(w)`: for the
/// weight vectors the model holds (entries in [0, 1]) that is `w / ||w||_1`. A vector whose sum
/// is not positive (never left by training, see [`project`]) gives the uniform vector. The one
/// definition: training, export and serving use it, and `torch::normalise` is it on tensors.
#[doc(alias = "weight vector")]
#[doc(alias = "normalize")]
pub fn normalise(w: &[f32]) -> Vec<f32> {
    let s: f32 = w.iter().sum();
    if s > 0.0 { w.iter().map(|x| x / s).collect() } else { vec![1.0 / w.len().max(1) as f32; w.len()] }
}

/// Projects a weight vector back into the feasible set after an update: every entry into
/// [0, 1]; the trained module's entry (index `trained`) up to at least `floor` (a weight held at
/// 0 passes no gradient to its module, see `PpoConfig::min_trained_weight`); and a vector left
/// all zero replaced by `fallback` (of the same length: training passes the vector before the
/// update, normalised).
#[doc(alias = "weight vector")]
pub fn project(w: &mut [f32], trained: Option<usize>, floor: f32, fallback: &[f32]) {
    w.iter_mut().for_each(|x| *x = x.clamp(0.0, 1.0));
    if let Some(x) = trained.and_then(|k| w.get_mut(k))
        && *x < floor
    {
        *x = floor;
    }
    if w.iter().all(|x| *x == 0.0) {
        w.copy_from_slice(fallback);
    }
}

/// `out[b] = sum_k w_hat[k] * outputs[k][b]`, elementwise over rows of width `width`.
pub fn combine(w_hat: &[f32], outputs: &[&[f32]], out: &mut [f32]) {
    debug_assert_eq!(w_hat.len(), outputs.len());
    out.iter_mut().for_each(|x| *x = 0.0);
    for (wk, ak) in w_hat.iter().zip(outputs) {
        for (o, a) in out.iter_mut().zip(ak.iter()) {
            *o += wk * a;
        }
    }
}

impl Stack {
    /// An empty stack for the given spaces.
    pub fn new(observation_size: usize, action_space: ActionSpace) -> Self {
        Stack { observation_size, action_space, modules: Vec::new(), tasks: Vec::new() }
    }

    /// A stack with no module, whose spaces are placeholders: the first module trained into it
    /// (`algo::train_module`) gives it the spaces of that module's environment.
    pub fn empty() -> Self {
        Stack::new(0, ActionSpace::Discrete { n: 1 })
    }

    /// The task with this name.
    pub fn task(&self, name: &str) -> Result<&Task> {
        self.tasks.iter().find(|t| t.name == name).ok_or_else(|| Error::UnknownTask(name.to_string()))
    }

    /// Index of the module with this id.
    pub fn module_index(&self, id: &str) -> Option<usize> {
        self.modules.iter().position(|m| m.id == id)
    }

    /// The id the next module of `level` gets: `L0` for level 0, else `L{level}.{j}`.
    pub fn next_module_id(&self, level: u32) -> String {
        if level == 0 {
            return "L0".to_string();
        }
        let j = self.modules.iter().filter(|m| m.level == level).count() + 1;
        format!("L{level}.{j}")
    }

    /// Appends a module; every existing task gets weight 0 for it.
    pub fn push_module(&mut self, module: Module) {
        self.modules.push(module);
        for t in &mut self.tasks {
            t.weights.push(0.0);
        }
    }

    /// Inserts or replaces a task.
    pub fn set_task(&mut self, task: Task) {
        match self.tasks.iter_mut().find(|t| t.name == task.name) {
            Some(t) => *t = task,
            None => self.tasks.push(task),
        }
    }

    /// Checks every invariant a loaded or trained stack must hold; the message says what is wrong.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let width = self.action_space.output_size();
        if self.observation_size == 0 || width == 0 {
            return Err("observation size and action size must be positive".into());
        }
        for m in &self.modules {
            if m.mlp.layers.is_empty() {
                return Err(format!("module {} has no layers", m.id));
            }
            if m.mlp.input_size() != self.observation_size {
                return Err(format!(
                    "module {} takes {} inputs, the stack's observation has {}",
                    m.id,
                    m.mlp.input_size(),
                    self.observation_size
                ));
            }
            if m.mlp.output_size() != width {
                return Err(format!(
                    "module {} outputs {} numbers, the action space needs {}",
                    m.id,
                    m.mlp.output_size(),
                    width
                ));
            }
            let mut prev = self.observation_size;
            for (i, l) in m.mlp.layers.iter().enumerate() {
                if l.input != prev || l.weight.len() != l.input * l.output || l.bias.len() != l.output {
                    return Err(format!("module {} layer {i} has inconsistent shapes", m.id));
                }
                if l.weight.iter().chain(&l.bias).any(|x| !x.is_finite()) {
                    return Err(format!("module {} layer {i} holds a non-finite parameter", m.id));
                }
                prev = l.output;
            }
            if let Some(norm) = &m.mlp.input_norm {
                norm.validate(self.observation_size).map_err(|e| format!("module {}: {e}", m.id))?;
            }
            for t in &m.mask {
                if self.tasks.iter().all(|x| &x.name != t) {
                    return Err(format!("module {} has task `{t}` in its mask, which the stack does not have", m.id));
                }
            }
        }
        for t in &self.tasks {
            if t.weights.len() != self.modules.len() {
                return Err(format!(
                    "task {} has {} weights for {} modules",
                    t.name,
                    t.weights.len(),
                    self.modules.len()
                ));
            }
            if let Some(w) = t.weights.iter().find(|w| !(0.0..=1.0).contains(*w)) {
                return Err(format!("task {} has weight {w} outside [0, 1]", t.name));
            }
            if t.weights.iter().all(|w| *w == 0.0) {
                return Err(format!("task {} has an all-zero weight vector", t.name));
            }
            match (self.action_space, &t.log_std) {
                (ActionSpace::Continuous { dim }, Some(s)) if s.len() == dim && s.iter().all(|x| x.is_finite()) => {}
                (ActionSpace::Continuous { dim }, _) => {
                    return Err(format!("task {} needs {dim} finite log-std values", t.name));
                }
                (ActionSpace::Discrete { .. }, None) => {}
                (ActionSpace::Discrete { .. }, Some(_)) => {
                    return Err(format!("task {} has a log-std for a discrete action space", t.name));
                }
            }
        }
        Ok(())
    }

    /// Each module's output for `batch` observations (row-major), in module order.
    pub fn module_outputs(&self, obs: &[f32], batch: usize) -> Vec<Vec<f32>> {
        let mut scratch = Scratch::default();
        self.modules
            .iter()
            .map(|m| {
                let mut out = Vec::new();
                m.mlp.forward(obs, batch, &mut out, &mut scratch);
                out
            })
            .collect()
    }

    /// The combined output (logits or Gaussian means) of `task` for `batch` observations.
    pub fn forward(&self, task: &str, obs: &[f32], batch: usize) -> Result<Vec<f32>> {
        let t = self.task(task)?;
        let outputs = self.module_outputs(obs, batch);
        let refs: Vec<&[f32]> = outputs.iter().map(Vec::as_slice).collect();
        let mut out = vec![0.0; batch * self.action_space.output_size()];
        combine(&normalise(&t.weights), &refs, &mut out);
        Ok(out)
    }
}

/// The action distribution of one row: `softmax(out)` or a Gaussian with mean `out`.
#[derive(Clone, Copy, Debug)]
pub enum Distribution<'a> {
    /// Discrete actions from logits.
    Categorical { logits: &'a [f32] },
    /// Continuous actions: mean and per-dimension log-std.
    Gaussian { mean: &'a [f32], log_std: &'a [f32] },
}

const HALF_LN_2PI: f32 = 0.918_938_5;

impl<'a> Distribution<'a> {
    /// The distribution of `space` with the combined output `head` of one row: categorical over
    /// logits for a discrete space, Gaussian with mean `head` and `log_std` for a continuous one
    /// (`log_std` is not read for a discrete space).
    pub fn for_space(space: ActionSpace, head: &'a [f32], log_std: &'a [f32]) -> Self {
        match space {
            ActionSpace::Discrete { .. } => Distribution::Categorical { logits: head },
            ActionSpace::Continuous { .. } => Distribution::Gaussian { mean: head, log_std },
        }
    }

    /// Draws an action.
    pub fn sample(&self, rng: &mut Rng) -> Action {
        match *self {
            Distribution::Categorical { logits } => {
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let total: f32 = logits.iter().map(|l| (l - max).exp()).sum();
                let mut u = rng.random::<f32>() * total;
                for (i, l) in logits.iter().enumerate() {
                    u -= (l - max).exp();
                    if u <= 0.0 {
                        return Action::Discrete(i);
                    }
                }
                Action::Discrete(logits.len() - 1)
            }
            Distribution::Gaussian { mean, log_std } => {
                Action::Continuous(mean.iter().zip(log_std).map(|(m, s)| m + s.exp() * standard_normal(rng)).collect())
            }
        }
    }

    /// The most likely action.
    pub fn mode(&self) -> Action {
        match *self {
            Distribution::Categorical { logits } => {
                let mut best = 0;
                for (i, l) in logits.iter().enumerate() {
                    if *l > logits[best] {
                        best = i;
                    }
                }
                Action::Discrete(best)
            }
            Distribution::Gaussian { mean, .. } => Action::Continuous(mean.to_vec()),
        }
    }

    /// log pi(action). Panics never: an action of the wrong kind or size gives -inf.
    pub fn log_prob(&self, action: &Action) -> f32 {
        match (*self, action) {
            (Distribution::Categorical { logits }, Action::Discrete(a)) if *a < logits.len() => {
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let lse = max + logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln();
                logits[*a] - lse
            }
            (Distribution::Gaussian { mean, log_std }, Action::Continuous(x)) if x.len() == mean.len() => mean
                .iter()
                .zip(log_std)
                .zip(x)
                .map(|((m, s), x)| {
                    let z = (x - m) / s.exp();
                    -0.5 * z * z - s - HALF_LN_2PI
                })
                .sum(),
            _ => f32::NEG_INFINITY,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::{Activation, Layer};

    fn linear(w: Vec<f32>, b: Vec<f32>, input: usize) -> Mlp {
        let output = b.len();
        Mlp {
            layers: vec![Layer { input, output, weight: w, bias: b }],
            activation: Activation::Tanh,
            input_norm: None,
        }
    }

    fn two_module_stack() -> Stack {
        let mut s = Stack::new(2, ActionSpace::Discrete { n: 2 });
        s.tasks.push(Task { name: "a".into(), weights: vec![], log_std: None });
        s.push_module(Module {
            level: 0,
            id: "L0".into(),
            mask: vec!["a".into()],
            mlp: linear(vec![1.0, 0.0, 0.0, 1.0], vec![0.0, 0.0], 2),
        });
        s.push_module(Module {
            level: 1,
            id: "L1.1".into(),
            mask: vec!["a".into()],
            mlp: linear(vec![0.0, 2.0, 2.0, 0.0], vec![1.0, -1.0], 2),
        });
        s.tasks[0].weights = vec![0.6, 0.2];
        s
    }

    #[test]
    fn combination_matches_hand_computation() {
        let s = two_module_stack();
        // obs (1, 3): L0 -> (1, 3); L1.1 -> (2*3+1, 2*1-1) = (7, 1).
        // w_hat = (0.75, 0.25): out = (0.75 + 1.75, 2.25 + 0.25) = (2.5, 2.5).
        let out = s.forward("a", &[1.0, 3.0], 1).unwrap();
        assert!((out[0] - 2.5).abs() < 1e-6 && (out[1] - 2.5).abs() < 1e-6, "{out:?}");
        let d = Distribution::Categorical { logits: &out };
        assert!((d.log_prob(&Action::Discrete(0)) - 0.5f32.ln()).abs() < 1e-6);
    }

    #[test]
    fn normalise_and_project() {
        let w = normalise(&[0.2, 0.6, 0.2]);
        assert_eq!(w, [0.2, 0.6, 0.2]);
        let w = normalise(&[0.5, 0.5, 1.0]);
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6 && (w[2] - 0.5).abs() < 1e-6);
        let mut p = vec![-0.3, 0.4, 1.7];
        project(&mut p, None, 0.5, &[0.2, 0.3, 0.5]);
        assert_eq!(p, vec![0.0, 0.4, 1.0]);
        // The trained module's floor, and the fallback for a vector clamped to all zeros.
        let mut p = vec![0.3, -0.2, 0.001];
        project(&mut p, Some(2), 0.01, &[0.2, 0.3, 0.5]);
        assert_eq!(p, vec![0.3, 0.0, 0.01]);
        let mut p = vec![-0.3, 0.0, -1.0];
        project(&mut p, None, 0.01, &[0.2, 0.3, 0.5]);
        assert_eq!(p, vec![0.2, 0.3, 0.5]);
        let mut p = vec![-0.3, 0.0, -1.0];
        project(&mut p, Some(1), 0.01, &[0.2, 0.3, 0.5]);
        assert_eq!(p, vec![0.0, 0.01, 0.0], "the floor keeps the vector from collapsing");
        // Sums that are not positive normalise to the uniform vector.
        assert_eq!(normalise(&[0.0, 0.0]), [0.5, 0.5]);
        assert_eq!(normalise(&[1e-9, 3e-9]), [0.25, 0.75]);
        assert!(normalise(&[]).is_empty());
    }

    #[test]
    fn gaussian_log_prob_matches_formula() {
        let (mean, log_std) = ([0.5f32, -1.0], [0.0f32, (2.0f32).ln()]);
        let d = Distribution::Gaussian { mean: &mean, log_std: &log_std };
        let x = Action::Continuous(vec![1.5, 1.0]);
        // dim 0: z = 1, dim 1: z = 1 with sigma 2.
        let want = -0.5 - HALF_LN_2PI + (-0.5 - 2.0f32.ln() - HALF_LN_2PI);
        assert!((d.log_prob(&x) - want).abs() < 1e-5);
        assert_eq!(d.log_prob(&Action::Discrete(0)), f32::NEG_INFINITY);
    }

    #[test]
    fn validate_rejects_bad_weights() {
        let mut s = two_module_stack();
        assert!(s.validate().is_ok());
        s.tasks[0].weights[1] = 1.5;
        assert!(s.validate().unwrap_err().contains("outside [0, 1]"));
        s.tasks[0].weights = vec![0.0, 0.0];
        assert!(s.validate().unwrap_err().contains("all-zero"));
        s.tasks[0].weights = vec![0.5];
        assert!(s.validate().unwrap_err().contains("2 modules"));
    }
}
