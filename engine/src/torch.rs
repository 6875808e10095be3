//! The `tch` side of the engine: trainable copies of modules, and the reference computation of a
//! stack's action distribution that inference results are checked against.
use tch::{Kind, Tensor, nn};

use crate::error::{Error, Result};
use crate::mlp::{Activation, Layer, Mlp};
use crate::space::{Action, ActionSpace};
use crate::stack::{Stack, normalise};

/// A module's MLP as `tch` variables (trainable when created in a trainable path).
#[derive(Debug)]
pub struct TorchMlp {
    layers: Vec<(Tensor, Tensor)>,
    activation: Activation,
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
        TorchMlp { layers, activation: mlp.activation }
    }

    /// Forward pass of a `[batch, input]` tensor.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let n = self.layers.len();
        let mut h = x.shallow_clone();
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
        Mlp { layers, activation: self.activation }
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
    let w_hat = normalise(&t.weights);
    tch::no_grad(|| {
        let mut out = Tensor::zeros([batch as i64, stack.action_space.output_size() as i64], (Kind::Float, tch::Device::Cpu));
        for (i, (m, w)) in stack.modules.iter().zip(&w_hat).enumerate() {
            let tm = TorchMlp::from_mlp(&(vs.root() / format!("m{i}")), &m.mlp);
            out += tm.forward(&x) * (*w as f64);
        }
        Ok(out)
    })
}

/// log pi(a | s) for each row, as the engine's `tch` computation gives it.
pub fn stack_log_probs(stack: &Stack, task: &str, obs: &[f32], batch: usize, actions: &[Action]) -> Result<Vec<f32>> {
    if actions.len() != batch {
        return Err(Error::InvalidInput { field: "actions".into(), reason: format!("expected {batch}, got {}", actions.len()) });
    }
    let out = stack_forward(stack, task, obs, batch)?;
    let t = stack.task(task)?;
    tch::no_grad(|| match stack.action_space {
        ActionSpace::Discrete { n } => {
            let idx = actions
                .iter()
                .map(|a| match a {
                    Action::Discrete(i) if *i < n => Ok(*i as i64),
                    _ => Err(Error::InvalidInput { field: "actions".into(), reason: format!("need indices below {n}") }),
                })
                .collect::<Result<Vec<i64>>>()?;
            let lp = out.log_softmax(-1, Kind::Float).gather(1, &Tensor::from_slice(&idx).unsqueeze(1), false);
            Ok(to_vec(&lp))
        }
        ActionSpace::Continuous { dim } => {
            let mut xs = Vec::with_capacity(batch * dim);
            for a in actions {
                match a {
                    Action::Continuous(x) if x.len() == dim => xs.extend_from_slice(x),
                    _ => return Err(Error::InvalidInput { field: "actions".into(), reason: format!("need vectors of {dim}") }),
                }
            }
            let log_std = Tensor::from_slice(t.log_std.as_deref().unwrap_or(&[])).view([1, dim as i64]);
            let x = Tensor::from_slice(&xs).view([batch as i64, dim as i64]);
            Ok(to_vec(&gaussian_log_prob(&out, &log_std, &x)))
        }
    })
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
    /// Forward pass of `[batch, input]` with the parameters in `flat`.
    pub fn forward(&self, flat: &Tensor, x: &Tensor) -> Tensor {
        let n = self.layers.len();
        let mut h = x.shallow_clone();
        for (i, &(off, out, inp)) in self.layers.iter().enumerate() {
            let w = flat.narrow(0, off as i64, (out * inp) as i64).view([out as i64, inp as i64]);
            let b = flat.narrow(0, (off + out * inp) as i64, out as i64);
            h = h.linear(&w, Some(&b));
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
