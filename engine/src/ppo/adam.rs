//! Adam with gradient-norm clipping, written out so that its state can be checkpointed.
use tch::Tensor;

use super::checkpoint::{AdamMoments, AdamState};
use crate::torch::to_vec;

/// Adam's decay rates of the first and second moment estimates.
const ADAM_BETAS: (f64, f64) = (0.9, 0.999);
/// Adam's denominator term (CleanRL's 1e-5 rather than PyTorch's default 1e-8).
const ADAM_EPS: f64 = 1e-5;

/// Adam (Kingma and Ba 2015) computed as PyTorch's `torch.optim.Adam` does (no weight decay, no
/// AMSGrad), over the flat vector `theta` and, when it is learned, the weight vector `w` with
/// its own learning-rate multiplier. Written out with tensor operations (rather than
/// `tch::nn::Adam`) so that its moments can go into a [`Checkpoint`].
pub(crate) struct Adam {
    /// Steps taken (the bias corrections' exponent).
    step: u64,
    vars: Vec<AdamVar>,
}

/// One variable Adam updates.
struct AdamVar {
    /// The variable (a shallow copy: the same storage and gradient).
    param: Tensor,
    /// First moment estimate.
    m: Tensor,
    /// Second moment estimate.
    v: Tensor,
    /// Its learning rate relative to the base one.
    lr_scale: f64,
}

impl Adam {
    /// Zero moments for `vars`, each with its learning-rate multiplier.
    pub(crate) fn new(vars: &[(&Tensor, f64)]) -> Self {
        let vars = vars
            .iter()
            .map(|&(p, lr_scale)| AdamVar { param: p.shallow_clone(), m: p.zeros_like(), v: p.zeros_like(), lr_scale })
            .collect();
        Adam { step: 0, vars }
    }

    /// Takes over a checkpointed state (its lengths were checked against the variables).
    pub(super) fn restore(&mut self, state: &AdamState) {
        self.step = state.step;
        tch::no_grad(|| {
            for (var, mo) in self.vars.iter_mut().zip(&state.moments) {
                var.m.copy_(&Tensor::from_slice(&mo.m));
                var.v.copy_(&Tensor::from_slice(&mo.v));
            }
        });
    }

    /// The state, for a checkpoint.
    pub(super) fn state(&self) -> AdamState {
        AdamState {
            step: self.step,
            moments: self.vars.iter().map(|v| AdamMoments { m: to_vec(&v.m), v: to_vec(&v.v) }).collect(),
        }
    }

    /// Zeroes every variable's gradient.
    pub(crate) fn zero_grad(&mut self) {
        for var in &mut self.vars {
            var.param.zero_grad();
        }
    }

    /// Scales the accumulated gradients so that their global 2-norm is at most `max_norm`
    /// (see [`clip`]).
    pub(crate) fn clip_grad_norm(&mut self, max_norm: f64) {
        let mut grads: Vec<Tensor> = self.vars.iter().map(|v| v.param.grad()).filter(Tensor::defined).collect();
        clip(&mut grads, max_norm);
    }

    /// One Adam step with base learning rate `lr` on the variables' accumulated gradients.
    pub(crate) fn step(&mut self, lr: f64) {
        let grads: Vec<Tensor> = self.vars.iter().map(|v| v.param.grad()).collect();
        self.step_with(lr, &grads);
    }

    /// [`clip_grad_norm`](Self::clip_grad_norm) then [`step`](Self::step) on gradients given
    /// one per variable, in the variables' order (an undefined one leaves its variable as it
    /// is), instead of the accumulated ones: for a caller that computes them itself.
    pub(crate) fn clip_and_step(&mut self, grads: &mut [Tensor], max_norm: f64, lr: f64) {
        let mut defined: Vec<Tensor> = grads.iter().filter(|g| g.defined()).map(Tensor::shallow_clone).collect();
        clip(&mut defined, max_norm);
        self.step_with(lr, grads);
    }

    /// One Adam step with base learning rate `lr` and gradient `grads[i]` for variable `i`:
    /// `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
    /// `p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.
    fn step_with(&mut self, lr: f64, grads: &[Tensor]) {
        self.step += 1;
        let (b1, b2) = ADAM_BETAS;
        let t = self.step as f64;
        let bias_correction1 = 1.0 - b1.powf(t);
        let bias_correction2_sqrt = (1.0 - b2.powf(t)).sqrt();
        tch::no_grad(|| {
            for (var, g) in self.vars.iter_mut().zip(grads) {
                if !g.defined() {
                    continue;
                }
                // The same kernels, with the same roundings, as PyTorch's single-tensor Adam on
                // the CPU: `addcmul_(t1, t2, value=c)` is `self + c t1 t2` and
                // `addcdiv_(t1, t2, value=c)` is `self + c t1 / t2`, evaluated left to right.
                let _ = var.m.lerp_(g, 1.0 - b1);
                let _ = var.v.g_mul_scalar_(b2).addcmul_(&(g * (1.0 - b2)), g);
                let mut denom = var.v.sqrt();
                let _ = denom.g_div_scalar_(bias_correction2_sqrt).g_add_scalar_(ADAM_EPS);
                let step_size = lr * var.lr_scale / bias_correction1;
                let _ = var.param.addcdiv_(&(&var.m * -step_size), &denom);
            }
        });
    }
}

/// Scales `grads` in place so that their global 2-norm is at most `max_norm`, as PyTorch's
/// `clip_grad_norm_`: `g *= min(1, max_norm / (norm + 1e-6))`.
fn clip(grads: &mut [Tensor], max_norm: f64) {
    if grads.is_empty() {
        return;
    }
    tch::no_grad(|| {
        let norms: Vec<Tensor> = grads.iter().map(Tensor::norm).collect();
        let total = Tensor::stack(&norms, 0).norm();
        let coef = ((total + 1e-6).reciprocal() * max_norm).clamp_max(1.0);
        for g in grads {
            let _ = g.g_mul_(&coef);
        }
    });
}
