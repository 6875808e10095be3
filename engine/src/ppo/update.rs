//! The PPO update: epochs of minibatch steps on one rollout with the clipped surrogate, the
//! (optionally clipped) value loss and the entropy bonus.
use rand::seq::SliceRandom;
use tch::{Kind, Tensor};

use super::{PpoConfig, Trainer};
use crate::error::Result;
use crate::stack::normalise;
use crate::torch::{self, log_prob_entropy};

/// The last minibatch's losses.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Losses {
    pub(super) policy: f32,
    pub(super) value: f32,
    pub(super) entropy: f32,
}

/// Where the numbers of one sample sit in a row of the sample table:
/// `[obs | frozen outputs | action | logp_old | value_old | advantage | return]`.
#[derive(Clone, Copy)]
struct Columns {
    obs_size: i64,
    frozen: i64,
    action: i64,
    action_size: i64,
    tail: i64,
}

impl Trainer {
    /// Epochs of minibatch updates on the rollout in the buffer at learning rate `lr` and
    /// entropy coefficient `entropy_coef`; stops
    /// with [`Error::Cancelled`](crate::error::Error::Cancelled) before the next epoch or
    /// minibatch once `cancelled` says so.
    pub(super) fn update(
        &mut self,
        adv: &[f32],
        ret: &[f32],
        (lr, entropy_coef): (f64, f64),
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Losses> {
        let (table, cols) = self.sample_table(adv, ret);
        let rows = adv.len();
        // Without a learned w the normalised weights are constants.
        let fixed_w_hat = Tensor::from_slice(&normalise(&self.params.w));
        let log_std = self.params.log_std_at.map(|(o, l)| self.params.theta.narrow(0, o as i64, l as i64));
        let cfg = &self.setup.config;
        // Only the rows whose step happened (all of them for local environments).
        let mut idx: Vec<i64> = (0..rows).filter(|&r| self.buf.valid[r]).map(|r| r as i64).collect();
        if idx.is_empty() {
            return Ok(Losses::default());
        }
        let minibatches = cfg.minibatches.min(idx.len());
        let mb = idx.len() / minibatches;
        let mut last = None;
        for _ in 0..cfg.epochs {
            super::stop_if(cancelled)?;
            idx.shuffle(&mut self.policy_rng);
            let shuffled = table.index_select(0, &Tensor::from_slice(&idx));
            for k in 0..minibatches {
                super::stop_if(cancelled)?;
                let m = shuffled.narrow(0, (k * mb) as i64, mb as i64);
                let (pg_loss, v_loss, entropy) = self.minibatch_losses(&m, cols, &fixed_w_hat, log_std.as_ref())?;
                let loss = &pg_loss - &entropy * entropy_coef + &v_loss * cfg.value_coef;
                self.opt.zero_grad();
                loss.backward();
                self.opt.clip_grad_norm(cfg.max_grad_norm);
                self.opt.step(lr);
                last = Some((pg_loss, v_loss, entropy));
            }
        }
        match last {
            Some((p, v, e)) => {
                Ok(Losses { policy: f32::try_from(&p)?, value: f32::try_from(&v)?, entropy: f32::try_from(&e)? })
            }
            None => Ok(Losses::default()),
        }
    }

    /// One table of every per-sample number, so that a minibatch is one row gather and views.
    fn sample_table(&self, adv: &[f32], ret: &[f32]) -> (Tensor, Columns) {
        let (buf, rows) = (&self.buf, adv.len());
        let (obs_size, width, kf) = (self.envs.observation_size(), self.width(), self.setup.frozen.len());
        let continuous = matches!(self.space, crate::space::ActionSpace::Continuous { .. });
        let action_size = if continuous { width } else { 1 };
        let cols = obs_size + kf * width + action_size + 4;
        let mut table = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            table.extend_from_slice(&buf.obs[r * obs_size..(r + 1) * obs_size]);
            let fw = kf * width;
            table.extend_from_slice(&buf.frozen[r * fw..(r + 1) * fw]);
            if continuous {
                table.extend_from_slice(&buf.actions_f[r * width..(r + 1) * width]);
            } else {
                table.push(buf.actions_i[r] as f32);
            }
            table.extend_from_slice(&[buf.logp[r], buf.values[r], adv[r], ret[r]]);
        }
        let table = Tensor::from_slice(&table).view([rows as i64, cols as i64]);
        let (obs_size, frozen_cols) = (obs_size as i64, (kf * width) as i64);
        let action = obs_size + frozen_cols;
        let action_size = action_size as i64;
        (table, Columns { obs_size, frozen: obs_size, action, action_size, tail: action + action_size })
    }

    /// The surrogate, value and entropy terms of minibatch `m` (rows of the sample table).
    fn minibatch_losses(
        &self,
        m: &Tensor,
        cols: Columns,
        fixed_w_hat: &Tensor,
        log_std: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let cfg = &self.setup.config;
        let o = m.narrow(1, 0, cols.obs_size);
        let out = self.policy_output(m, &o, cols, fixed_w_hat)?;
        let act = m.narrow(1, cols.action, cols.action_size);
        let (logp, entropy) = log_prob_entropy(&out, &act, log_std, self.width());
        let tail = m.narrow(1, cols.tail, 4);
        let (logp_old, v_old, mut a, r) = (tail.select(1, 0), tail.select(1, 1), tail.select(1, 2), tail.select(1, 3));
        if cfg.normalize_advantages && m.size()[0] > 1 {
            a = (&a - a.mean(Kind::Float)) / (a.std(true) + 1e-8);
        }
        let ratio = (&logp - logp_old).exp();
        let pg1 = -&a * &ratio;
        let pg2 = -&a * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
        let pg_loss = pg1.maximum(&pg2).mean(Kind::Float);
        let v = self.params.critic.forward(&self.params.theta, &o).squeeze_dim(1);
        Ok((pg_loss, value_loss(cfg, &v, &v_old, &r), entropy))
    }

    /// The combined output (logits or means) of the minibatch's observations `o`: the cached
    /// frozen outputs and the trained module's, weighted by `w_hat`.
    fn policy_output(&self, m: &Tensor, o: &Tensor, cols: Columns, fixed_w_hat: &Tensor) -> Result<Tensor> {
        let p = &self.params;
        let (kf, width) = (self.setup.frozen.len() as i64, self.width() as i64);
        let w_hat = match &p.w_var {
            Some(w) => torch::normalise(w),
            None => fixed_w_hat.shallow_clone(),
        };
        let frozen = (kf > 0).then(|| m.narrow(1, cols.frozen, kf * width).view([m.size()[0], kf, width]));
        let trained: Vec<Tensor> = p.module.iter().map(|module| module.forward(&p.theta, o)).collect();
        torch::combine(&w_hat, frozen.as_ref(), &trained)
    }
}

/// Half the squared error of the values `v` against the returns `r`, clipped around the old
/// values `v_old` as CleanRL does when asked.
fn value_loss(cfg: &PpoConfig, v: &Tensor, v_old: &Tensor, r: &Tensor) -> Tensor {
    if cfg.clip_value_loss {
        let v_clipped = v_old + (v - v_old).clamp(-cfg.clip, cfg.clip);
        let l1 = (v - r).square();
        let l2 = (v_clipped - r).square();
        l1.maximum(&l2).mean(Kind::Float) * 0.5
    } else {
        (v - r).square().mean(Kind::Float) * 0.5
    }
}
