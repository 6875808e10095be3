//! The PPO update: epochs of minibatch steps on one rollout with the clipped surrogate, the
//! (optionally clipped) value loss and the entropy bonus.
use rand::seq::SliceRandom;
use tch::{Kind, Tensor};

use super::{PpoConfig, Trainer};
use crate::error::Result;
use crate::stack::normalise;
use crate::torch::{self, FlatMlp, log_prob_entropy};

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
        let leaves = Leaves::of(&self.params);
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
                let (pg_loss, v_loss, entropy) = self.minibatch_losses(&m, cols, &fixed_w_hat, &leaves)?;
                let loss = &pg_loss - &entropy * entropy_coef + &v_loss * cfg.value_coef;
                let mut grads = leaves.gradients(&loss, self.params.w_var.as_ref());
                self.opt.clip_and_step(&mut grads, cfg.max_grad_norm, lr);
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
        leaves: &Leaves,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let cfg = &self.setup.config;
        let o = m.narrow(1, 0, cols.obs_size);
        let out = self.policy_output(m, &o, cols, fixed_w_hat, leaves)?;
        let act = m.narrow(1, cols.action, cols.action_size);
        let (logp, entropy) = log_prob_entropy(&out, &act, leaves.log_std.as_ref(), self.width());
        let tail = m.narrow(1, cols.tail, 4);
        let (logp_old, v_old, mut a, r) = (tail.select(1, 0), tail.select(1, 1), tail.select(1, 2), tail.select(1, 3));
        if cfg.normalize_advantages && m.size()[0] > 1 {
            a = (&a - a.mean(Kind::Float)) / (a.std(true) + 1e-8);
        }
        let ratio = (&logp - logp_old).exp();
        let pg1 = -&a * &ratio;
        let pg2 = -&a * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
        let pg_loss = pg1.maximum(&pg2).mean(Kind::Float);
        let v = self.params.critic.forward(&leaves.critic, &o).squeeze_dim(1);
        Ok((pg_loss, value_loss(cfg, &v, &v_old, &r), entropy))
    }

    /// The combined output (logits or means) of the minibatch's observations `o`: the cached
    /// frozen outputs and the trained module's, weighted by `w_hat`.
    fn policy_output(
        &self,
        m: &Tensor,
        o: &Tensor,
        cols: Columns,
        fixed_w_hat: &Tensor,
        leaves: &Leaves,
    ) -> Result<Tensor> {
        let p = &self.params;
        let (kf, width) = (self.setup.frozen.len() as i64, self.width() as i64);
        let w_hat = match &p.w_var {
            Some(w) => torch::normalise(w),
            None => fixed_w_hat.shallow_clone(),
        };
        let frozen = (kf > 0).then(|| m.narrow(1, cols.frozen, kf * width).view([m.size()[0], kf, width]));
        let trained: Vec<Tensor> =
            p.module.iter().zip(&leaves.module).map(|(module, layers)| module.forward(layers, o)).collect();
        torch::combine(&w_hat, frozen.as_ref(), &trained)
    }
}

/// The parts of `theta` (critic, module, log-std) as trainable leaves over its storage, for one
/// update: Adam's in-place steps on `theta` are what the next minibatch sees, and the backward
/// pass gives each part a gradient of its own size, which [`gradients`](Self::gradients) puts
/// back in `theta`'s layout (the same numbers as the gradient of `theta` itself, without a
/// zero-filled copy of all of `theta` per part).
struct Leaves {
    critic: Vec<(usize, Tensor, Tensor)>,
    module: Option<Vec<(usize, Tensor, Tensor)>>,
    log_std: Option<Tensor>,
    /// Every leaf in `theta`'s order, with its offset.
    in_order: Vec<(usize, Tensor)>,
    /// Length of `theta`.
    len: usize,
}

impl Leaves {
    fn of(p: &super::Params) -> Self {
        Self::new(&p.theta, &p.critic, p.module.as_ref(), p.log_std_at)
    }

    /// The leaves of `theta` laid out as the critic, the module and the log-std at `log_std_at`.
    fn new(theta: &Tensor, critic: &FlatMlp, module: Option<&FlatMlp>, log_std_at: Option<(usize, usize)>) -> Self {
        let flat = theta.detach();
        let critic = critic.leaves(&flat);
        let module = module.map(|m| m.leaves(&flat));
        let log_std = log_std_at.map(|(o, l)| (o, flat.narrow(0, o as i64, l as i64).set_requires_grad(true)));
        let layers = critic.iter().chain(module.iter().flatten());
        let mut in_order: Vec<(usize, Tensor)> = layers
            .flat_map(|(off, w, b)| [(*off, w.shallow_clone()), (off + w.numel(), b.shallow_clone())])
            .chain(log_std.iter().map(|(o, t)| (*o, t.shallow_clone())))
            .collect();
        in_order.sort_by_key(|(off, _)| *off);
        let len = theta.numel();
        Leaves { critic, module, log_std: log_std.map(|(_, t)| t), in_order, len }
    }

    /// The gradients of `loss` in the optimiser's order: `theta`'s (the parts' gradients end to
    /// end, zeros for a part the loss does not reach), then `w`'s when it is learned.
    fn gradients(&self, loss: &Tensor, w: Option<&Tensor>) -> Vec<Tensor> {
        let mut inputs: Vec<&Tensor> = self.in_order.iter().map(|(_, t)| t).collect();
        inputs.extend(w);
        let mut grads = Tensor::run_backward(&[loss], &inputs, false, false);
        let w_grad = w.and_then(|_| grads.pop());
        let parts: Vec<Tensor> = grads
            .iter()
            .zip(&self.in_order)
            .map(|(g, (_, t))| if g.defined() { g.reshape([-1]) } else { t.detach().zeros_like().reshape([-1]) })
            .collect();
        let theta = Tensor::cat(&parts, 0);
        debug_assert_eq!(theta.numel(), self.len, "the leaves cover theta");
        let mut out = vec![theta];
        out.extend(w_grad);
        out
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

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::env::Rng;
    use crate::mlp::{Activation, Mlp};
    use crate::torch::{FlatBuilder, to_vec};

    /// The forward pass through narrow views of a trainable `theta` (the computation before
    /// the leaves).
    fn through_views(theta: &Tensor, sizes: &[(usize, usize, usize)], x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for (i, &(off, out, inp)) in sizes.iter().enumerate() {
            let w = theta.narrow(0, off as i64, (out * inp) as i64).view([out as i64, inp as i64]);
            let b = theta.narrow(0, (off + out * inp) as i64, out as i64);
            h = h.linear(&w, Some(&b));
            if i + 1 < sizes.len() {
                h = h.tanh();
            }
        }
        h
    }

    fn layout(mlp: &Mlp, start: usize) -> Vec<(usize, usize, usize)> {
        let mut off = start;
        mlp.layers
            .iter()
            .map(|l| {
                let at = off;
                off += l.weight.len() + l.bias.len();
                (at, l.output, l.input)
            })
            .collect()
    }

    #[test]
    fn leaf_gradients_are_the_gradient_of_theta_bit_for_bit() {
        let mut rng = Rng::seed_from_u64(4);
        let critic = Mlp::orthogonal(&[5, 7, 1], 1.0, Activation::Tanh, &mut rng);
        let module = Mlp::orthogonal(&[5, 6, 3], 1.0, Activation::Tanh, &mut rng);
        let mut fb = FlatBuilder::default();
        let (fc, fm) = (fb.push_mlp(&critic), fb.push_mlp(&module));
        let log_std_at = fb.push_vec(&[0.1, -0.2, 0.3]);
        let x = Tensor::from_slice(&(0..4 * 5).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>()).view([4, 5]);
        let act = Tensor::from_slice(&(0..4 * 3).map(|i| (i as f32 * 0.11).cos()).collect::<Vec<_>>()).view([4, 3]);
        let w = Tensor::from_slice(&[0.6f32, 0.4]).set_requires_grad(true);
        let frozen = Tensor::from_slice(&[0.5f32; 12]).view([4, 3]);
        // A loss through every part: the critic, the module combined with a frozen output by
        // `w`, and a Gaussian with the log-std.
        let loss_of = |v: Tensor, out: Tensor, ls: &Tensor| {
            let out = torch::combine(&torch::normalise(&w), Some(&frozen.unsqueeze(1)), &[out]).unwrap();
            let (lp, ent) = log_prob_entropy(&out, &act, Some(ls), 3);
            lp.mean(Kind::Float) - ent * 0.01 + v.square().mean(Kind::Float)
        };
        let theta = Tensor::from_slice(&fb.values).set_requires_grad(true);
        let (o, l) = log_std_at;
        let reference = loss_of(
            through_views(&theta, &layout(&critic, 0), &x),
            through_views(&theta, &layout(&module, fc_len(&critic)), &x),
            &theta.narrow(0, o as i64, l as i64),
        );
        reference.backward();
        let (want_theta, want_w) = (to_vec(&theta.grad()), to_vec(&w.grad()));
        let _ = w.grad().zero_();

        let leaves = Leaves::new(&theta, &fc, Some(&fm), Some(log_std_at));
        let module_layers = leaves.module.as_ref().unwrap();
        let loss =
            loss_of(fc.forward(&leaves.critic, &x), fm.forward(module_layers, &x), leaves.log_std.as_ref().unwrap());
        let grads = leaves.gradients(&loss, Some(&w));
        assert_eq!(grads.len(), 2);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
        assert_eq!(bits(&to_vec(&grads[0])), bits(&want_theta));
        assert_eq!(bits(&to_vec(&grads[1])), bits(&want_w));
        assert!(want_theta.iter().all(|g| *g != 0.0), "every part is reached: {want_theta:?}");
        // Without the log-std in the loss its part of the gradient is zeros.
        let loss = loss_of(
            fc.forward(&leaves.critic, &x),
            fm.forward(module_layers, &x),
            &Tensor::zeros([3], (Kind::Float, tch::Device::Cpu)),
        );
        let g = to_vec(&leaves.gradients(&loss, None)[0]);
        assert_eq!(g.len(), fb.values.len());
        assert!(g[o..o + l].iter().all(|x| *x == 0.0) && g[..o].iter().any(|x| *x != 0.0));
    }

    fn fc_len(mlp: &Mlp) -> usize {
        mlp.layers.iter().map(|l| l.weight.len() + l.bias.len()).sum()
    }
}
