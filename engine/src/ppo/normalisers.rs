//! Observation normalisation and reward scaling, as CleanRL's `ppo_continuous_action` wraps its
//! environments (Gymnasium's `NormalizeObservation` and `NormalizeReward`, then a clip to
//! [-10, 10]).
//!
//! The observation normaliser is part of what is trained: the trained module and the critic see
//! observations normalised with the running mean and variance, and the module leaves the run
//! with them frozen as its [`InputNorm`]. Frozen modules keep their own. A trained module that
//! already has one (L0-only fine-tuning) keeps it fixed. Reward scaling only changes the
//! rewards PPO learns from: the episode returns reported are the environment's.
use serde::{Deserialize, Serialize};

use super::packed;
use crate::mlp::InputNorm;

/// Added to the variance before the square root, as Gymnasium does.
const EPSILON: f64 = 1e-8;
/// Normalised observations and scaled rewards are clipped to [-CLIP, CLIP] (CleanRL's 10).
pub const CLIP: f32 = 10.0;

/// Running mean and (population) variance of vectors, merged batch by batch (Chan et al.'s
/// parallel update, Gymnasium's `RunningMeanStd`, with its starting count of 1e-4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    #[serde(with = "packed::f64s")]
    mean: Vec<f64>,
    #[serde(with = "packed::f64s")]
    var: Vec<f64>,
    #[serde(with = "packed::f64_bits")]
    count: f64,
}

impl RunningMeanStd {
    /// Mean 0 and variance 1 for vectors of `width` numbers.
    pub fn new(width: usize) -> Self {
        RunningMeanStd { mean: vec![0.0; width], var: vec![1.0; width], count: 1e-4 }
    }

    /// Merges the rows of `batch` (of the width) for which `take` says so.
    pub fn update(&mut self, batch: &[f32], take: impl Fn(usize) -> bool) {
        let width = self.mean.len().max(1);
        let rows: Vec<&[f32]> = batch.chunks(width).enumerate().filter(|(i, _)| take(*i)).map(|(_, r)| r).collect();
        if rows.is_empty() {
            return;
        }
        let n = rows.len() as f64;
        let total = self.count + n;
        for i in 0..self.mean.len() {
            let batch_mean = rows.iter().map(|r| f64::from(r[i])).sum::<f64>() / n;
            let batch_var = rows.iter().map(|r| (f64::from(r[i]) - batch_mean).powi(2)).sum::<f64>() / n;
            let delta = batch_mean - self.mean[i];
            let m2 = self.var[i] * self.count + batch_var * n + delta * delta * self.count * n / total;
            self.mean[i] += delta * n / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// The normalisation of the current statistics.
    pub fn input_norm(&self) -> InputNorm {
        InputNorm {
            mean: self.mean.iter().map(|m| *m as f32).collect(),
            std: self.var.iter().map(|v| (v + EPSILON).sqrt() as f32).collect(),
            clip: CLIP,
        }
    }

    /// Whether it fits vectors of `width` numbers and holds finite statistics.
    fn fits(&self, width: usize) -> bool {
        let finite = self.mean.iter().chain(&self.var).all(|x| x.is_finite()) && self.count.is_finite();
        self.mean.len() == width && self.var.len() == width && finite && self.var.iter().all(|v| *v >= 0.0)
    }
}

/// How the trained module and the critic see observations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsNorm {
    /// As the environment gives them.
    Off,
    /// Through the trained module's own normalisation, kept as it is.
    Fixed(InputNorm),
    /// Through running statistics, updated with every observation the policy acts on.
    Running(RunningMeanStd),
}

/// Reward scaling: each environment's running discounted return, and the running variance of
/// those returns, by whose standard deviation rewards are divided.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardScale {
    #[serde(with = "packed::f64s")]
    returns: Vec<f64>,
    stats: RunningMeanStd,
}

/// A run's normalisation state (in its checkpoints: a resumed run normalises exactly as the
/// uninterrupted one). Equal when the statistics are (the view follows from them).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Normalisers {
    /// The observations'.
    pub obs: ObsNorm,
    /// The rewards', when they are scaled.
    pub rewards: Option<RewardScale>,
    /// The normalisation of `obs` now (the identity when off), recomputed after each update of it.
    #[serde(skip)]
    view: Option<InputNorm>,
}

impl PartialEq for Normalisers {
    fn eq(&self, other: &Self) -> bool {
        self.obs == other.obs && self.rewards == other.rewards
    }
}

impl Default for Normalisers {
    fn default() -> Self {
        Normalisers { obs: ObsNorm::Off, rewards: None, view: None }
    }
}

impl RewardScale {
    /// Each environment's running discounted return.
    pub fn returns(&self) -> &[f64] {
        &self.returns
    }
}

impl Normalisers {
    /// The normalisers of a run: `obs` as decided, rewards scaled when `scale_rewards`.
    pub fn new(obs: ObsNorm, scale_rewards: bool) -> Self {
        let rewards = scale_rewards.then(|| RewardScale { returns: Vec::new(), stats: RunningMeanStd::new(1) });
        let mut n = Normalisers { obs, rewards, view: None };
        n.refresh();
        n
    }

    fn refresh(&mut self) {
        self.view = match &self.obs {
            ObsNorm::Off => None,
            ObsNorm::Fixed(norm) => Some(norm.clone()),
            ObsNorm::Running(stats) => Some(stats.input_norm()),
        };
    }

    /// Takes in the observations the policy is about to act on (rows of `valid` environments
    /// update running statistics), then normalises `obs` in place.
    pub fn observe(&mut self, obs: &mut [f32], valid: impl Fn(usize) -> bool) {
        if let ObsNorm::Running(stats) = &mut self.obs {
            stats.update(obs, valid);
            self.view = Some(stats.input_norm());
        }
        self.normalise(obs);
    }

    /// Normalises `obs` in place with the current statistics (no update).
    pub fn normalise(&self, obs: &mut [f32]) {
        if let Some(norm) = &self.view {
            norm.apply(obs);
        }
    }

    /// The normalisation a module trained now leaves with (none when off).
    pub fn input_norm(&self) -> Option<InputNorm> {
        self.view.clone()
    }

    /// Scales one step's `rewards` in place (unchanged when rewards are not scaled): each valid
    /// environment's return `G = gamma G + r` updates the statistics, the reward is divided by
    /// their standard deviation and clipped, and `G` restarts where an episode `ended`.
    pub fn scale_rewards(&mut self, rewards: &mut [f32], ended: &[bool], valid: &[bool], gamma: f32) {
        let Some(scale) = &mut self.rewards else { return };
        // A batch that says nothing of its moves (`follow`) keeps its size; new ones start at 0.
        scale.returns.resize(rewards.len(), 0.0);
        for (g, r) in scale.returns.iter_mut().zip(rewards.iter()) {
            *g = *g * f64::from(gamma) + f64::from(*r);
        }
        let returns: Vec<f32> = scale.returns.iter().map(|g| *g as f32).collect();
        scale.stats.update(&returns, |i| valid[i]);
        let std = (scale.stats.var[0] + EPSILON).sqrt();
        for (e, r) in rewards.iter_mut().enumerate() {
            *r = ((f64::from(*r) / std) as f32).clamp(-CLIP, CLIP);
            if ended[e] {
                scale.returns[e] = 0.0;
            }
        }
    }

    /// The batch's environments moved between two rollouts (`from[e]`: where environment `e`
    /// was before, `None` for a new one; see `EnvBatch::moved`): each running return follows its
    /// environment, and a new one starts at 0.
    pub fn follow(&mut self, from: &[Option<usize>]) {
        let Some(scale) = &mut self.rewards else { return };
        let before = std::mem::take(&mut scale.returns);
        scale.returns = from.iter().map(|f| f.and_then(|i| before.get(i).copied()).unwrap_or(0.0)).collect();
    }

    /// Checks a checkpoint's state fits a run that normalises as `self` does, and takes it.
    pub fn restore(&mut self, from: &Normalisers, observation_size: usize) -> Result<(), String> {
        // A fixed normalisation is the trained module's, which the fingerprint covers: the
        // run keeps its own (JSON need not give back its f32s bit for bit).
        let obs_fits = match (&self.obs, &from.obs) {
            (ObsNorm::Off, ObsNorm::Off) | (ObsNorm::Fixed(_), ObsNorm::Fixed(_)) => true,
            (ObsNorm::Running(_), ObsNorm::Running(s)) => s.fits(observation_size),
            _ => false,
        };
        let rewards_fit = match (&self.rewards, &from.rewards) {
            (None, None) => true,
            (Some(_), Some(s)) => s.stats.fits(1) && s.returns.iter().all(|g| g.is_finite()),
            _ => false,
        };
        if !(obs_fits && rewards_fit) {
            return Err("its observation or reward normalisation is not this run's".into());
        }
        if let ObsNorm::Running(_) = self.obs {
            self.obs = from.obs.clone();
        }
        self.rewards = from.rewards.clone();
        self.refresh();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_statistics_match_the_whole_sample() {
        let mut s = RunningMeanStd::new(2);
        let rows: Vec<f32> =
            (0..60).map(|i| ((i * 37 % 11) as f32 - 3.0) * if i % 2 == 0 { 1.0 } else { 0.1 }).collect();
        for chunk in rows.chunks(10) {
            s.update(chunk, |_| true);
        }
        for i in 0..2 {
            let xs: Vec<f64> = rows.iter().skip(i).step_by(2).map(|x| f64::from(*x)).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
            // The starting count of 1e-4 (mean 0, var 1) is all that differs.
            assert!((s.mean[i] - mean).abs() < 1e-4, "{} vs {mean}", s.mean[i]);
            assert!((s.var[i] - var).abs() < 1e-4 * (1.0 + var), "{} vs {var}", s.var[i]);
        }
        let norm = s.input_norm();
        let mut x = [s.mean[0] as f32, 1e9];
        norm.apply(&mut x);
        assert_eq!(x, [0.0, CLIP]);
    }

    #[test]
    fn rewards_are_divided_by_the_std_of_the_discounted_return() {
        let mut n = Normalisers::new(ObsNorm::Off, true);
        let mut returns = [0.0f64; 2];
        let mut all = Vec::new();
        for t in 0..50 {
            let mut r = [-(t as f32), 2.0];
            let ended = [t % 7 == 6, false];
            for e in 0..2 {
                returns[e] = returns[e] * 0.9 + f64::from(r[e]);
                all.push(returns[e]);
            }
            let raw = r;
            n.scale_rewards(&mut r, &ended, &[true, true], 0.9);
            let mean = all.iter().sum::<f64>() / all.len() as f64;
            let var = all.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / all.len() as f64;
            for e in 0..2 {
                let want = ((f64::from(raw[e]) / (var + EPSILON).sqrt()) as f32).clamp(-CLIP, CLIP);
                assert!((r[e] - want).abs() <= 1e-3 * want.abs().max(1e-3), "step {t}: {} vs {want}", r[e]);
            }
            for e in 0..2 {
                if ended[e] {
                    returns[e] = 0.0;
                }
            }
        }
        // Off: untouched.
        let mut r = [3.0];
        Normalisers::new(ObsNorm::Off, false).scale_rewards(&mut r, &[false], &[true], 0.9);
        assert_eq!(r, [3.0]);
    }

    #[test]
    fn restore_refuses_another_kind_of_state() {
        let running = Normalisers::new(ObsNorm::Running(RunningMeanStd::new(3)), true);
        let mut off = Normalisers::new(ObsNorm::Off, true);
        assert!(off.restore(&running, 3).is_err());
        let mut other = running.clone();
        assert!(other.restore(&running, 4).is_err());
        assert!(other.restore(&Normalisers::new(ObsNorm::Running(RunningMeanStd::new(3)), false), 3).is_err());
        let mut fed = running.clone();
        fed.observe(&mut [1.0, 2.0, 3.0], |_| true);
        other.restore(&fed, 3).unwrap();
        assert_eq!(other.input_norm(), fed.input_norm());
    }
}
