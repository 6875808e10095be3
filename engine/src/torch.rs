//! The `tch` side of the engine: trainable copies of modules, and the reference computation of a
//! stack's action distribution that inference results are checked against.
use tch::{Kind, Tensor, nn};

use crate::error::{Error, Result};
use crate::mlp::{Activation, InputNorm, Layer, Mlp};
use crate::space::{Action, ActionSpace};
use crate::stack::Stack;

/// A module's MLP as `tch` variables (trainable when created in a trainable path).
#[derive(Debug)]
pub struct TorchMlp {
    layers: Vec<(Tensor, Tensor)>,
    activation: Activation,
    input_norm: Option<InputNorm>,
}

impl TorchMlp {
    /// Copies `mlp` into variables under `path` (`l{i}_weight`, `l{i}_bias`).
    pub fn from_mlp(path: &nn::Path, mlp: &Mlp) -> Self {
        let layers = mlp
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let w = Tensor::from_slice(&l.weight).view([l.output as i64, l.input as i64]);
                let b = Tensor::from_slice(&l.bias);
                (path.var_copy(&format!("l{i}_weight"), &w), path.var_copy(&format!("l{i}_bias"), &b))
            })
            .collect();
        TorchMlp { layers, activation: mlp.activation, input_norm: mlp.input_norm.clone() }
    }

    /// Forward pass of a `[batch, input]` tensor (through the input normalisation first).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let n = self.layers.len();
        let mut h = match &self.input_norm {
            Some(norm) => {
                let (mean, std) = (Tensor::from_slice(&norm.mean), Tensor::from_slice(&norm.std));
                ((x - mean) / std).clamp(-f64::from(norm.clip), f64::from(norm.clip))
            }
            None => x.shallow_clone(),
        };
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.linear(w, Some(b));
            if i + 1 < n {
                h = match self.activation {
                    Activation::Tanh => h.tanh(),
                    Activation::Relu => h.relu(),
                };
            }
        }
        h
    }

    /// Writes the current parameter values into `mlp` (which must have the same shapes).
    pub fn copy_into(&self, mlp: &mut Mlp) {
        for ((w, b), l) in self.layers.iter().zip(mlp.layers.iter_mut()) {
            let (nw, nb) = (l.weight.len(), l.bias.len());
            w.copy_data(&mut l.weight, nw);
            b.copy_data(&mut l.bias, nb);
        }
    }

    /// A plain-Rust copy of the current parameters.
    pub fn to_mlp(&self) -> Mlp {
        let layers = self
            .layers
            .iter()
            .map(|(w, b)| {
                let (output, input) = (w.size()[0] as usize, w.size()[1] as usize);
                let mut l = Layer { input, output, weight: vec![0.0; input * output], bias: vec![0.0; output] };
                w.copy_data(&mut l.weight, input * output);
                b.copy_data(&mut l.bias, output);
                l
            })
            .collect();
        Mlp { layers, activation: self.activation, input_norm: self.input_norm.clone() }
    }
}

/// Copies a tensor of `f32`s into a `Vec`.
pub fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t.to_kind(Kind::Float).contiguous();
    let n = t.numel();
    let mut v = vec![0.0f32; n];
    t.copy_data(&mut v, n);
    v
}

fn check_obs(stack: &Stack, obs: &[f32], batch: usize) -> Result<()> {
    if obs.len() != batch * stack.observation_size {
        return Err(Error::InvalidInput {
            field: "observation".into(),
            reason: format!("expected {} x {} numbers, got {}", batch, stack.observation_size, obs.len()),
        });
    }
    Ok(())
}

/// The combined module output of `task` computed with `tch` (in a throwaway variable store).
pub fn stack_forward(stack: &Stack, task: &str, obs: &[f32], batch: usize) -> Result<Tensor> {
    check_obs(stack, obs, batch)?;
    let t = stack.task(task)?;
    let vs = nn::VarStore::new(tch::Device::Cpu);
    let x = Tensor::from_slice(obs).view([batch as i64, stack.observation_size as i64]);
    let w_hat = Tensor::from_slice(&crate::stack::normalise(&t.weights));
    tch::no_grad(|| {
        let outputs: Vec<Tensor> = stack
            .modules
            .iter()
            .enumerate()
            .map(|(i, m)| TorchMlp::from_mlp(&(vs.root() / format!("m{i}")), &m.mlp).forward(&x))
            .collect();
        if outputs.is_empty() {
            let width = stack.action_space.output_size() as i64;
            return Ok(Tensor::zeros([batch as i64, width], (Kind::Float, tch::Device::Cpu)));
        }
        combine(&w_hat, None, &outputs)
    })
}

/// [`normalise`](crate::stack::normalise) on a tensor, with gradients: `w / sum(w)`, the
/// uniform vector (no gradient) when the sum is not positive.
pub fn normalise(w: &Tensor) -> Tensor {
    let s = w.sum(Kind::Float);
    if s.double_value(&[]) > 0.0 { w / s } else { w.ones_like() / w.numel() as f64 }
}

/// [`combine`](crate::stack::combine) on tensors, with gradients: `sum_k w_hat[k] * a_k` over
/// `[batch, width]` module outputs `a_k` in module order, the first ones possibly given
/// `stacked` as `[batch, k, width]` (PPO's cached frozen outputs), the rest one by one.
pub fn combine(w_hat: &Tensor, stacked: Option<&Tensor>, single: &[Tensor]) -> Result<Tensor> {
    if let ([a], None, 1) = (single, stacked, w_hat.numel()) {
        // One module: `w_hat` is [1] (and `w / sum(w)` has no gradient), so `a * 1 == a` exactly;
        // skipping the product saves two autograd nodes per minibatch of PPO from scratch.
        return Ok(a.shallow_clone());
    }
    let mut out: Option<Tensor> = None;
    let mut k = 0;
    if let Some(s) = stacked {
        k = s.size()[1];
        out = Some((s * w_hat.narrow(0, 0, k).view([1, k, 1])).sum_dim_intlist(1, false, Kind::Float));
    }
    for a in single {
        let term = a * w_hat.narrow(0, k, 1);
        out = Some(match out {
            Some(x) => x + term,
            None => term,
        });
        k += 1;
    }
    out.ok_or_else(|| Error::FailedPrecondition("nothing to combine".into()))
}

/// log pi(a | s) for each row, as the engine's `tch` computation gives it.
pub fn stack_log_probs(stack: &Stack, task: &str, obs: &[f32], batch: usize, actions: &[Action]) -> Result<Vec<f32>> {
    if actions.len() != batch {
        return Err(Error::InvalidInput {
            field: "actions".into(),
            reason: format!("expected {batch}, got {}", actions.len()),
        });
    }
    let out = stack_forward(stack, task, obs, batch)?;
    let t = stack.task(task)?;
    let (acts, log_std) = match stack.action_space {
        ActionSpace::Discrete { n } => {
            let idx = actions
                .iter()
                .map(|a| match a {
                    Action::Discrete(i) if *i < n => Ok(*i as i64),
                    _ => {
                        Err(Error::InvalidInput { field: "actions".into(), reason: format!("need indices below {n}") })
                    }
                })
                .collect::<Result<Vec<i64>>>()?;
            (Tensor::from_slice(&idx).unsqueeze(1), None)
        }
        ActionSpace::Continuous { dim } => {
            let mut xs = Vec::with_capacity(batch * dim);
            for a in actions {
                match a {
                    Action::Continuous(x) if x.len() == dim => xs.extend_from_slice(x),
                    _ => {
                        return Err(Error::InvalidInput {
                            field: "actions".into(),
                            reason: format!("need vectors of {dim}"),
                        });
                    }
                }
            }
            let log_std = Tensor::from_slice(t.log_std.as_deref().unwrap_or(&[]));
            (Tensor::from_slice(&xs).view([batch as i64, dim as i64]), Some(log_std))
        }
    };
    let width = stack.action_space.output_size();
    Ok(to_vec(&tch::no_grad(|| log_prob_entropy(&out, &acts, log_std.as_ref(), width).0)))
}

/// The action distribution of `[batch, width]` combined outputs `out` on tensors, with
/// gradients (the tensor side of `stack::Distribution::for_space`): categorical over logits
/// without a log-std, Gaussian with mean `out` and `log_std` (`[width]`) with one. Returns
/// log pi(a | s) of the actions `act` per row (`[batch, 1]` indices, or `[batch, width]`
/// vectors) and the mean entropy.
pub fn log_prob_entropy(out: &Tensor, act: &Tensor, log_std: Option<&Tensor>, width: usize) -> (Tensor, Tensor) {
    match log_std {
        Some(ls) => {
            let ls = ls.view([1, width as i64]);
            let lp = gaussian_log_prob(out, &ls, act);
            let ent = ls.sum(Kind::Float) + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln()) * width as f64;
            (lp, ent)
        }
        None => {
            let lsm = out.log_softmax(-1, Kind::Float);
            let lp = lsm.gather(1, &act.to_kind(Kind::Int64), false).squeeze_dim(1);
            let ent = -(lsm.exp() * &lsm).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
            (lp, ent)
        }
    }
}

/// Sum over the last dimension of the diagonal Gaussian log-density.
pub fn gaussian_log_prob(mean: &Tensor, log_std: &Tensor, x: &Tensor) -> Tensor {
    let z = (x - mean) / log_std.exp();
    (z.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(-1, false, Kind::Float)
}

/// Where one MLP's layers sit inside a flat parameter vector. Training keeps every trainable
/// number in one `tch` variable: Adam and gradient clipping then cost a handful of kernel
/// launches per step instead of a dozen per tensor, which dominates at these small sizes.
#[derive(Clone, Debug)]
pub struct FlatMlp {
    layers: Vec<(usize, usize, usize)>, // (offset, output, input); the bias follows the weight
    activation: Activation,
}

/// Builds a flat parameter vector out of MLPs and extra vectors, remembering their places.
#[derive(Default, Debug)]
pub struct FlatBuilder {
    /// The values, in order.
    pub values: Vec<f32>,
}

impl FlatBuilder {
    /// Appends an MLP's parameters.
    pub fn push_mlp(&mut self, mlp: &Mlp) -> FlatMlp {
        let layers = mlp
            .layers
            .iter()
            .map(|l| {
                let off = self.values.len();
                self.values.extend_from_slice(&l.weight);
                self.values.extend_from_slice(&l.bias);
                (off, l.output, l.input)
            })
            .collect();
        FlatMlp { layers, activation: mlp.activation }
    }

    /// Appends a plain vector; returns its (offset, length).
    pub fn push_vec(&mut self, v: &[f32]) -> (usize, usize) {
        let off = self.values.len();
        self.values.extend_from_slice(v);
        (off, v.len())
    }
}

impl FlatMlp {
    /// This MLP's layers as trainable leaves over the storage of `flat` (which must not require
    /// gradients itself: pass a `detach`ed copy): `(offset, weight [out, in], bias)` per layer.
    /// An in-place change of `flat` is what the leaves hold next, and each leaf's gradient has
    /// its own size (narrow views of a trainable `flat` would each give a zero-filled gradient
    /// of all of `flat` in the backward pass, to be summed).
    pub fn leaves(&self, flat: &Tensor) -> Vec<(usize, Tensor, Tensor)> {
        self.layers
            .iter()
            .map(|&(off, out, inp)| {
                let w = flat.narrow(0, off as i64, (out * inp) as i64).view([out as i64, inp as i64]);
                let b = flat.narrow(0, (off + out * inp) as i64, out as i64);
                (off, w.set_requires_grad(true), b.set_requires_grad(true))
            })
            .collect()
    }

    /// Forward pass of `[batch, input]` through `layers` (as [`leaves`](Self::leaves) gives them).
    pub fn forward(&self, layers: &[(usize, Tensor, Tensor)], x: &Tensor) -> Tensor {
        let n = layers.len();
        let mut h = x.shallow_clone();
        for (i, (_, w, b)) in layers.iter().enumerate() {
            h = h.linear(w, Some(b));
            if i + 1 < n {
                h = match self.activation {
                    Activation::Tanh => h.tanh(),
                    Activation::Relu => h.relu(),
                };
            }
        }
        h
    }

    /// Copies this MLP's numbers out of a plain copy of the flat vector into `mlp`.
    pub fn copy_into(&self, flat: &[f32], mlp: &mut Mlp) {
        for (&(off, out, inp), l) in self.layers.iter().zip(mlp.layers.iter_mut()) {
            l.weight.copy_from_slice(&flat[off..off + out * inp]);
            l.bias.copy_from_slice(&flat[off + out * inp..off + out * inp + out]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Rng;
    use crate::onnx::{module_from_onnx, module_to_onnx};
    use crate::runtime::{self, ModuleSession};
    use crate::stack::{Module, Task};
    use rand::SeedableRng;

    fn random_mlp(seed: u64) -> Mlp {
        let mut rng = Rng::seed_from_u64(seed);
        let mut m = Mlp::orthogonal(&[27, 64, 64, 4], 1.0, Activation::Tanh, &mut rng);
        for (i, l) in m.layers.iter_mut().enumerate() {
            l.bias.iter_mut().enumerate().for_each(|(j, b)| *b = 0.01 * (i + j) as f32 - 0.2);
        }
        m
    }

    #[test]
    fn module_round_trip_tch_onnx_ort() {
        runtime::init().unwrap();
        let mlp = random_mlp(5);
        let batch = 13;
        let obs: Vec<f32> = (0..batch * 27).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        // Stored ONNX file -> back into an Mlp -> into tch (for further training).
        let bytes = module_to_onnx(&mlp, "L0");
        let back = module_from_onnx(&bytes).unwrap();
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let tm = TorchMlp::from_mlp(&vs.root(), &back);
        let x = Tensor::from_slice(&obs).view([batch as i64, 27]);
        let from_tch = to_vec(&tch::no_grad(|| tm.forward(&x)));
        assert_eq!(from_tch.len(), batch * 4);
        // Identical outputs after the round trip, the tch copy agreeing with the original.
        assert_eq!(tm.to_mlp(), mlp);
        let plain = mlp.forward_vec(&obs, batch);
        for (a, b) in from_tch.iter().zip(&plain) {
            assert!((a - b).abs() < 1e-5, "tch {a} vs plain {b}");
        }
        // ONNX Runtime on the same file agrees with tch within 1e-5.
        let mut s = ModuleSession::from_bytes(&bytes, 1).unwrap();
        let from_ort = s.run(&obs, batch).unwrap();
        for (a, b) in from_tch.iter().zip(&from_ort) {
            assert!((a - b).abs() < 1e-5, "tch {a} vs ort {b}");
        }
    }

    #[test]
    fn flat_mlp_matches_torch_mlp() {
        let (a, b) = (random_mlp(1), random_mlp(2));
        let mut fb = FlatBuilder::default();
        let fa = fb.push_mlp(&a);
        let fbm = fb.push_mlp(&b);
        let theta = Tensor::from_slice(&fb.values);
        let x = Tensor::from_slice(&vec![0.3f32; 2 * 27]).view([2, 27]);
        let (la, lb) = (fa.leaves(&theta), fbm.leaves(&theta));
        let ya = to_vec(&fa.forward(&la, &x));
        let yb = to_vec(&fbm.forward(&lb, &x));
        assert_eq!(ya.len(), 8);
        let (pa, pb) = (a.forward_vec(&[0.3; 54], 2), b.forward_vec(&[0.3; 54], 2));
        assert!(ya.iter().zip(&pa).all(|(u, v)| (u - v).abs() < 1e-5));
        assert!(yb.iter().zip(&pb).all(|(u, v)| (u - v).abs() < 1e-5));
        let mut back = b.clone();
        back.layers.iter_mut().for_each(|l| l.weight.iter_mut().for_each(|w| *w = 0.0));
        fbm.copy_into(&fb.values, &mut back);
        assert_eq!(back, b);
        // The leaves are views of `theta`: an in-place change of it is what they hold.
        assert_eq!(lb[0].0, a.layers.iter().map(|l| l.weight.len() + l.bias.len()).sum::<usize>());
        let _ = tch::no_grad(|| theta.shallow_clone().fill_(0.5));
        assert_eq!(to_vec(&lb[2].2), vec![0.5; 4]);
        assert!(lb.iter().all(|(_, w, b)| w.requires_grad() && b.requires_grad()));
    }

    #[test]
    fn stack_log_probs_match_plain_combination() {
        let mut s = Stack::new(27, ActionSpace::Discrete { n: 4 });
        s.tasks.push(Task { name: "t".into(), weights: vec![], log_std: None });
        s.push_module(Module { level: 0, id: "L0".into(), mask: vec!["t".into()], mlp: random_mlp(3) });
        s.push_module(Module { level: 1, id: "L1.1".into(), mask: vec!["t".into()], mlp: random_mlp(4) });
        s.tasks[0].weights = vec![0.3, 0.9];
        let obs: Vec<f32> = (0..3 * 27).map(|i| (i as f32 * 0.07).sin()).collect();
        let actions = vec![Action::Discrete(0), Action::Discrete(3), Action::Discrete(2)];
        let lp = stack_log_probs(&s, "t", &obs, 3, &actions).unwrap();
        let out = s.forward("t", &obs, 3).unwrap();
        for (b, a) in actions.iter().enumerate() {
            let d = crate::stack::Distribution::Categorical { logits: &out[b * 4..b * 4 + 4] };
            assert!((d.log_prob(a) - lp[b]).abs() < 1e-5);
        }
        assert!(matches!(stack_log_probs(&s, "nope", &obs, 3, &actions), Err(Error::UnknownTask(_))));
        assert!(matches!(stack_log_probs(&s, "t", &obs[1..], 3, &actions), Err(Error::InvalidInput { .. })));
    }

    #[test]
    fn tensor_combination_is_the_plain_one() {
        let mut rng = Rng::seed_from_u64(9);
        let outputs: Vec<Vec<f32>> =
            (0..3).map(|_| (0..5 * 4).map(|_| crate::mlp::standard_normal(&mut rng)).collect()).collect();
        let tensors: Vec<Tensor> = outputs.iter().map(|o| Tensor::from_slice(o).view([5, 4])).collect();
        let stacked = Tensor::stack(&tensors[..2], 1);
        // Ordinary vectors, one that sums to less than 1e-8, one of zeros (both forms fall back
        // to the uniform vector), one with a single module.
        for w in [vec![0.3f32, 0.9, 0.0], vec![1.0, 0.0, 0.0], vec![2e-9, 1e-9, 4e-9], vec![0.0, 0.0, 0.0]] {
            let plain_hat = crate::stack::normalise(&w);
            let tensor_hat = normalise(&Tensor::from_slice(&w));
            let got = to_vec(&tensor_hat);
            for (a, b) in got.iter().zip(&plain_hat) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "w {w:?}: tensor {got:?}, plain {plain_hat:?}");
            }
            assert!((got.iter().sum::<f32>() - 1.0).abs() < 1e-6, "{w:?} normalises to {got:?}");
            let refs: Vec<&[f32]> = outputs.iter().map(Vec::as_slice).collect();
            let mut plain = vec![0.0; 5 * 4];
            crate::stack::combine(&plain_hat, &refs, &mut plain);
            let one_by_one = to_vec(&combine(&tensor_hat, None, &tensors).unwrap());
            let cached = to_vec(&combine(&tensor_hat, Some(&stacked), &tensors[2..]).unwrap());
            for ((a, b), c) in plain.iter().zip(&one_by_one).zip(&cached) {
                assert!((a - b).abs() < 1e-5 && (a - c).abs() < 1e-5, "w {w:?}: plain {a}, tensor {b} / {c}");
            }
        }
        assert!(combine(&Tensor::from_slice(&[1.0f32]), None, &[]).is_err());
        // A learned w keeps its gradient through the normalisation.
        let w = Tensor::from_slice(&[0.5f32, 0.25, 0.25]).set_requires_grad(true);
        let y = combine(&normalise(&w), Some(&stacked), &tensors[2..]).unwrap().sum(Kind::Float);
        y.backward();
        assert!(to_vec(&w.grad()).iter().all(|g| g.is_finite() && *g != 0.0));
    }
}
