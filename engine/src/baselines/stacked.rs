//! `K` actor-critic networks of one shape, stacked along a leading dimension so that MLSH's
//! sub-policies (and its master, `K = 1`) take their PPO steps together: one batched forward,
//! backward and Adam step for all `K` instead of `K` rounds of small tensor operations, whose
//! per-call overhead was most of MLSH's time. Each member still computes what it did alone: its
//! own minibatches (padded, with zero weight on the padding), the mean of its own loss, its own
//! gradient-norm clip and its own Adam step count; a member with no minibatch at a step is left
//! bitwise unchanged. A member's actor gives logits ([`Head::Categorical`]: MLSH's master and
//! discrete sub-policies) or the means of a Gaussian whose per-dimension log-std is a learned
//! parameter of the member ([`Head::Gaussian`]: continuous sub-policies, as openai/mlsh's
//! diagonal Gaussian policies).
use tch::{Kind, Tensor};

use super::net;
use crate::env::Rng;
use crate::mlp::{Activation, Layer, Mlp};
use crate::torch::to_vec;

/// Adam's decay rates and denominator term, as [`crate::ppo::adam`]'s.
const BETAS: (f64, f64) = (0.9, 0.999);
const EPS: f64 = 1e-5;

/// The PPO settings of one update.
#[derive(Clone, Copy, Debug)]
pub struct PpoStep {
    /// Clip range of the ratio and of the value.
    pub clip: f64,
    /// Epochs over the samples.
    pub epochs: usize,
    /// Global gradient-norm clip, per member.
    pub max_grad_norm: f64,
    /// Adam's learning rate.
    pub lr: f64,
}

/// What a member's actor outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// Logits over discrete actions (an action is its index).
    Categorical,
    /// The means of a diagonal Gaussian over `dims` numbers; the log-std (`dims` numbers, 0 at
    /// the start: std 1, as the engine's PPO starts) follows the critic in the member's row.
    Gaussian {
        /// Action dimensions.
        dims: usize,
    },
}

impl Head {
    /// Numbers per action in a [`MemberBatch`]: 1 (the index) or `dims`.
    pub fn action_width(self) -> usize {
        match self {
            Head::Categorical => 1,
            Head::Gaussian { dims } => dims,
        }
    }

    fn log_std_len(self) -> usize {
        match self {
            Head::Categorical => 0,
            Head::Gaussian { dims } => dims,
        }
    }
}

/// One member's samples for an update: observations `[rows * obs_size]`, actions, the
/// log-probabilities and values they were taken with, advantages, returns, the minibatch size
/// and, per epoch, the order of the rows.
#[derive(Clone, Debug, Default)]
pub struct MemberBatch {
    /// Observations, row after row.
    pub obs: Vec<f32>,
    /// Actions, [`Head::action_width`] numbers per row (a discrete action as its index).
    pub actions: Vec<f32>,
    /// log pi_old(a | s).
    pub logp: Vec<f32>,
    /// V_old(s).
    pub values: Vec<f32>,
    /// Advantages (already normalised).
    pub adv: Vec<f32>,
    /// Returns (the value targets).
    pub ret: Vec<f32>,
    /// Rows per minibatch.
    pub minibatch: usize,
    /// One permutation of the rows per epoch.
    pub orders: Vec<Vec<usize>>,
}

/// `K` actor-critics: every member's policy and critic parameters in one row of a `[K, P]`
/// leaf tensor (the actor's layers first, then the critic's, then a Gaussian head's log-std),
/// with Adam's moments alongside.
pub struct ActorCritics {
    actor_sizes: Vec<usize>,
    critic_sizes: Vec<usize>,
    head: Head,
    /// `[K, P]`, the parameters (the layers' trainable leaves are views of it).
    flat: Tensor,
    m: Tensor,
    v: Tensor,
    /// Adam steps taken by each member.
    steps: Vec<u64>,
}

impl ActorCritics {
    /// `k` members initialised as [`net::init`] does, member after member, actor before critic
    /// (a Gaussian head's log-std at 0, drawing nothing from `rng`).
    pub fn new(k: usize, actor_sizes: &[usize], critic_sizes: &[usize], head: Head, rng: &mut Rng) -> Self {
        let rows: Vec<Tensor> = (0..k)
            .map(|_| {
                let actor = net::init(actor_sizes, 0.01, rng);
                let critic = net::init(critic_sizes, 1.0, rng);
                let log_std = Tensor::zeros([head.log_std_len() as i64], (Kind::Float, tch::Device::Cpu));
                let parts: Vec<Tensor> =
                    actor.iter().chain(&critic).map(|p| p.detach().flatten(0, -1)).chain([log_std]).collect();
                Tensor::cat(&parts, 0)
            })
            .collect();
        let flat = Tensor::stack(&rows, 0);
        let (m, v) = (flat.zeros_like().detach(), flat.zeros_like().detach());
        ActorCritics {
            actor_sizes: actor_sizes.to_vec(),
            critic_sizes: critic_sizes.to_vec(),
            head,
            flat,
            m,
            v,
            steps: vec![0; k],
        }
    }

    /// Number of members.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether there is no member.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// `(biases [K, 1, out], transposed weights [K, in, out])` of every layer of the actor
    /// (`critic` false) or the critic: trainable leaves that are views of the flat parameters,
    /// so that Adam's in-place steps on those are what the next forward pass sees, and a
    /// gradient is only its layer's size (a view of a trainable flat tensor would instead
    /// give every layer a zero-filled gradient of all parameters in the backward pass).
    fn layers(&self, critic: bool) -> Layers {
        let k = self.len() as i64;
        let mut at = if critic { count(&self.actor_sizes) } else { 0 } as i64;
        let sizes = if critic { &self.critic_sizes } else { &self.actor_sizes };
        sizes
            .windows(2)
            .map(|io| {
                let (i, o) = (io[0] as i64, io[1] as i64);
                let w = self.flat.narrow(1, at, o * i).view([k, o, i]).transpose(1, 2).set_requires_grad(true);
                let b = self.flat.narrow(1, at + o * i, o).unsqueeze(1).set_requires_grad(true);
                at += o * i + o;
                (b, w)
            })
            .collect()
    }

    /// The log-std of a Gaussian head as a trainable leaf (`[K, 1, dims]`, a view of the flat
    /// parameters); none for logits.
    fn log_std_leaf(&self) -> Option<Tensor> {
        let dims = self.head.log_std_len() as i64;
        let at = (count(&self.actor_sizes) + count(&self.critic_sizes)) as i64;
        (dims > 0).then(|| self.flat.narrow(1, at, dims).unsqueeze(1).set_requires_grad(true))
    }

    /// What the actors output.
    pub fn head(&self) -> Head {
        self.head
    }

    /// Member `k`'s log-std (empty for logits).
    pub fn log_std(&self, k: usize) -> Vec<f32> {
        let at = (count(&self.actor_sizes) + count(&self.critic_sizes)) as i64;
        to_vec(&self.flat.get(k as i64).narrow(0, at, self.head.log_std_len() as i64))
    }

    /// Member `k`'s actor and critic as plain-Rust networks (the fast path for rollouts).
    pub fn member(&self, k: usize) -> (Mlp, Mlp) {
        let row = to_vec(&self.flat.get(k as i64));
        let actor = mlp_of(&row, &self.actor_sizes);
        let critic = mlp_of(&row[count(&self.actor_sizes)..], &self.critic_sizes);
        (actor, critic)
    }

    /// Every number of member `k` (actor and critic), bit for bit.
    pub fn bits(&self, k: usize) -> Vec<u32> {
        to_vec(&self.flat.get(k as i64)).into_iter().map(f32::to_bits).collect()
    }

    /// PPO on every member's `batches[k]` at once (clipped surrogate, clipped value loss with
    /// weight 0.25, no entropy bonus): per epoch, minibatch `j` of every member together.
    pub fn update(&mut self, batches: &[MemberBatch], s: &PpoStep) {
        assert_eq!(batches.len(), self.len(), "one batch per member");
        let chunks = |b: &MemberBatch| b.logp.len().div_ceil(b.minibatch.max(1));
        let max_chunks = batches.iter().map(chunks).max().unwrap_or(0);
        if max_chunks == 0 {
            return;
        }
        let data = Padded::new(batches, self.head.action_width());
        let nets = [self.layers(false), self.layers(true)];
        let log_std = self.log_std_leaf();
        for epoch in 0..s.epochs {
            for j in 0..max_chunks {
                let (index, weight, active) = data.minibatch(batches, epoch, j);
                if active.iter().any(|a| *a) {
                    self.minibatch_step((&nets, log_std.as_ref()), &data, (&index, &weight), &active, s);
                }
            }
        }
    }

    /// One PPO step of the actors and critics `nets` (and a Gaussian head's log-std) on the rows
    /// `index` (`[K * B]` into the padded samples), each member's loss the sum of its rows' losses
    /// times `weight` (`1 / rows` of its minibatch, 0 on padding).
    fn minibatch_step(
        &mut self,
        (nets, log_std): (&[Layers; 2], Option<&Tensor>),
        d: &Padded,
        (index, weight): (&Tensor, &Tensor),
        active: &[bool],
        s: &PpoStep,
    ) {
        let k = self.len() as i64;
        let after = d.obs_size + d.action_width;
        let rows = d.table.index_select(0, index).view([k, -1, after + COLUMNS]);
        let col = |c: i64| rows.select(2, after + c);
        let x = rows.narrow(2, 0, d.obs_size);
        let acts = rows.narrow(2, d.obs_size, d.action_width);
        let out = forward(&nets[0], &x);
        let logp = match log_std {
            Some(ls) => crate::torch::gaussian_log_prob(&out, ls, &acts),
            None => out.log_softmax(-1, Kind::Float).gather(2, &acts.to_kind(Kind::Int64), false).squeeze_dim(2),
        };
        let ratio = (logp - col(LOGP)).exp();
        let adv = col(ADV);
        let pg = -(&ratio * &adv).min_other(&(ratio.clamp(1.0 - s.clip, 1.0 + s.clip) * &adv));
        let value = forward(&nets[1], &x).squeeze_dim(2);
        let (ret, v_old) = (col(RET), col(VALUE));
        let v_clipped = &v_old + (&value - &v_old).clamp(-s.clip, s.clip);
        let v_loss = (&value - &ret).square().max_other(&(v_clipped - &ret).square());
        let loss = ((pg + v_loss * 0.25) * weight).sum(Kind::Float);
        let leaves: Vec<Tensor> = nets
            .iter()
            .flatten()
            .flat_map(|(b, w)| [w.shallow_clone(), b.shallow_clone()])
            .chain(log_std.map(Tensor::shallow_clone))
            .collect();
        let grads = Tensor::run_backward(&[loss], &leaves, false, false);
        // The gradient in the flat layout: per layer the weight `[out, in]`, then the bias; then
        // the log-std.
        let k = self.len() as i64;
        let layer_grads = &grads[..2 * (nets[0].len() + nets[1].len())];
        let flat_grad: Vec<Tensor> = layer_grads
            .chunks_exact(2)
            .flat_map(|wb| [wb[0].transpose(1, 2).reshape([k, -1]), wb[1].reshape([k, -1])])
            .chain(grads.get(layer_grads.len()).map(|g| g.reshape([k, -1])))
            .collect();
        self.adam_step(Tensor::cat(&flat_grad, 1), active, s);
    }

    /// Each active member's gradient clipped to norm `max_grad_norm` (as PyTorch's
    /// `clip_grad_norm_`), then its Adam step (PyTorch's, with [`crate::ppo::adam`]'s eps);
    /// inactive members keep their parameters, moments and step count.
    fn adam_step(&mut self, mut g: Tensor, active: &[bool], s: &PpoStep) {
        let (b1, b2) = BETAS;
        let mut step_size = Vec::with_capacity(active.len());
        let mut bc2_sqrt = Vec::with_capacity(active.len());
        for (steps, &on) in self.steps.iter_mut().zip(active) {
            *steps += u64::from(on);
            let t = *steps as f64;
            step_size.push(if on { (s.lr / (1.0 - b1.powf(t))) as f32 } else { 0.0 });
            bc2_sqrt.push(if on { (1.0 - b2.powf(t)).sqrt() as f32 } else { 1.0 });
        }
        let column = |v: &[f32]| Tensor::from_slice(v).unsqueeze(1);
        let on: Vec<f32> = active.iter().map(|a| f32::from(u8::from(*a))).collect();
        let (on, step_size, bc2_sqrt) = (column(&on), column(&step_size), column(&bc2_sqrt));
        let mask = on.gt(0.5);
        tch::no_grad(|| {
            let norm = g.square().sum_dim_intlist(1, true, Kind::Float).sqrt();
            let coef = ((norm + 1e-6).reciprocal() * s.max_grad_norm).clamp_max(1.0);
            let _ = g.g_mul_(&coef);
            if active.iter().all(|a| *a) {
                // Every member steps: in place, as PyTorch's Adam does.
                let _ = self.m.lerp_(&g, 1.0 - b1);
                let _ = self.v.g_mul_scalar_(b2).addcmul_(&(&g * (1.0 - b2)), &g);
                let denom = self.v.sqrt() / &bc2_sqrt + EPS;
                let _ = self.flat.addcdiv_(&(&self.m * -&step_size), &denom);
                return;
            }
            let _ = self.m.lerp_tensor_(&g, &(&on * (1.0 - b1)));
            let v_new = &self.v * b2 + (&g * (1.0 - b2)) * &g;
            self.v = v_new.where_self(&mask, &self.v);
            let denom = self.v.sqrt() / &bc2_sqrt + EPS;
            let stepped = &self.flat - &self.m * &step_size / denom;
            self.flat.copy_(&stepped.where_self(&mask, &self.flat));
        });
    }
}

/// A stacked network's layers, as [`ActorCritics::layers`] gives them.
type Layers = Vec<(Tensor, Tensor)>;

/// Forward pass of `x` (`[K, B, input]`, member `k`'s rows in `x[k]`) through every member's
/// network `layers`, tanh between layers: `[K, B, output]`.
fn forward(layers: &Layers, x: &Tensor) -> Tensor {
    let mut h = x.shallow_clone();
    for (i, (b, w)) in layers.iter().enumerate() {
        h = b.baddbmm(&h, w, 1.0, 1.0);
        if i + 1 < layers.len() {
            h = h.tanh();
        }
    }
    h
}

/// Number of parameters of an MLP of `sizes`.
fn count(sizes: &[usize]) -> usize {
    sizes.windows(2).map(|io| io[0] * io[1] + io[1]).sum()
}

/// The MLP of `sizes` whose parameters start at `flat[0]`, layer after layer (weight, bias).
fn mlp_of(flat: &[f32], sizes: &[usize]) -> Mlp {
    let mut at = 0;
    let layers = sizes
        .windows(2)
        .map(|io| {
            let (input, output) = (io[0], io[1]);
            let weight = flat[at..at + input * output].to_vec();
            let bias = flat[at + input * output..at + input * output + output].to_vec();
            at += input * output + output;
            Layer { input, output, weight, bias }
        })
        .collect();
    Mlp { layers, activation: Activation::Tanh, input_norm: None }
}

/// The columns after the observation and the action in a row of [`Padded::table`].
const LOGP: i64 = 0;
const VALUE: i64 = 1;
const ADV: i64 = 2;
const RET: i64 = 3;
const COLUMNS: i64 = 4;

/// Every member's samples padded to the longest (`rows` each), as one `[K * rows, obs_size +
/// action_width + 4]` table (observation, action, log-probability, value, advantage, return)
/// that a minibatch gathers its rows from.
struct Padded {
    rows: usize,
    obs_size: i64,
    action_width: i64,
    table: Tensor,
}

impl Padded {
    fn new(batches: &[MemberBatch], action_width: usize) -> Self {
        let rows = batches.iter().map(|b| b.logp.len()).max().unwrap_or(0).max(1);
        let obs_size = batches.iter().find(|b| !b.logp.is_empty()).map_or(1, |b| b.obs.len() / b.logp.len());
        let (a, width) = (action_width, obs_size + action_width + COLUMNS as usize);
        let mut table = vec![0.0f32; batches.len() * rows * width];
        for (k, b) in batches.iter().enumerate() {
            for (i, row) in table[k * rows * width..].chunks_exact_mut(width).take(b.logp.len()).enumerate() {
                row[..obs_size].copy_from_slice(&b.obs[i * obs_size..(i + 1) * obs_size]);
                row[obs_size..obs_size + a].copy_from_slice(&b.actions[i * a..(i + 1) * a]);
                row[obs_size + a..].copy_from_slice(&[b.logp[i], b.values[i], b.adv[i], b.ret[i]]);
            }
        }
        let table = Tensor::from_slice(&table).view([-1, width as i64]);
        Padded { rows, obs_size: obs_size as i64, action_width: a as i64, table }
    }

    /// Minibatch `j` of epoch `epoch` of every member: the rows (`[K * B]`, `B` the largest
    /// minibatch; padding points at the member's row 0), their weights (`[K, B]`) and which
    /// members have such a minibatch.
    fn minibatch(&self, batches: &[MemberBatch], epoch: usize, j: usize) -> (Tensor, Tensor, Vec<bool>) {
        let width = batches.iter().map(|b| b.minibatch.max(1)).max().unwrap_or(1);
        let mut index = vec![0i64; batches.len() * width];
        let mut weight = vec![0.0f32; batches.len() * width];
        let mut active = vec![false; batches.len()];
        for (k, b) in batches.iter().enumerate() {
            let mb = b.minibatch.max(1);
            let rows = b.orders.get(epoch).map_or(&[][..], |o| &o[(j * mb).min(o.len())..((j + 1) * mb).min(o.len())]);
            active[k] = !rows.is_empty();
            let base = (k * self.rows) as i64;
            for i in 0..width {
                index[k * width + i] = base + rows.get(i).copied().unwrap_or(0) as i64;
                if i < rows.len() {
                    weight[k * width + i] = 1.0 / rows.len() as f32;
                }
            }
        }
        let weight = Tensor::from_slice(&weight).view([batches.len() as i64, width as i64]);
        (Tensor::from_slice(&index), weight, active)
    }
}

#[cfg(test)]
mod tests {
    use rand::Rng as _;
    use rand::SeedableRng;
    use rand::seq::SliceRandom;

    use super::*;
    use crate::ppo::adam::Adam;

    const SIZES: [usize; 3] = [5, 8, 3];
    const CRITIC: [usize; 3] = [5, 8, 1];

    fn step() -> PpoStep {
        PpoStep { clip: 0.2, epochs: 3, max_grad_norm: 0.5, lr: 0.01 }
    }

    /// `rows` random samples with minibatches of `minibatch` rows, actions for `head`.
    fn batch(rows: usize, minibatch: usize, head: Head, rng: &mut Rng) -> MemberBatch {
        let mut f = |n: usize, scale: f32| (0..n).map(|_| rng.random_range(-scale..scale)).collect::<Vec<f32>>();
        let (obs, logp, values, adv, ret) = (f(rows * 5, 1.0), f(rows, 1.0), f(rows, 1.0), f(rows, 2.0), f(rows, 2.0));
        let logp = logp.iter().map(|x| x - 1.5).collect();
        let actions = match head {
            Head::Categorical => (0..rows).map(|_| rng.random_range(0..3) as f32).collect(),
            Head::Gaussian { dims } => (0..rows * dims).map(|_| rng.random_range(-2.0..2.0)).collect(),
        };
        let orders = (0..if rows > 0 { step().epochs } else { 0 })
            .map(|_| {
                let mut o: Vec<usize> = (0..rows).collect();
                o.shuffle(rng);
                o
            })
            .collect();
        MemberBatch { obs, actions, logp, values, adv, ret, minibatch, orders }
    }

    /// The update of one member alone, written as the unbatched PPO step of one network
    /// (`net::forward` on its own tensors, the engine's [`Adam`], a Gaussian's log-std as its
    /// own leaf): the reference the batched update must reproduce.
    fn reference(actor: &Mlp, critic: &Mlp, head: Head, b: &MemberBatch, s: &PpoStep) -> Vec<f32> {
        let (actor, critic) = (net::from_mlp(actor), net::from_mlp(critic));
        let log_std =
            Tensor::zeros([head.log_std_len() as i64], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let params: Vec<&Tensor> = actor.iter().chain(&critic).chain([&log_std]).collect();
        let mut opt = Adam::new(&params.iter().map(|p| (*p, 1.0)).collect::<Vec<_>>());
        let n = b.logp.len() as i64;
        let obs = Tensor::from_slice(&b.obs).view([n, 5]);
        let actions = Tensor::from_slice(&b.actions).view([n, head.action_width() as i64]);
        let col = |v: &[f32], i: &Tensor| Tensor::from_slice(v).index_select(0, i);
        for order in &b.orders {
            for chunk in order.chunks(b.minibatch) {
                let i = Tensor::from_slice(&chunk.iter().map(|&r| r as i64).collect::<Vec<_>>());
                let x = obs.index_select(0, &i);
                let (out, a) = (net::forward(&actor, &x), actions.index_select(0, &i));
                let logp = match head {
                    Head::Categorical => net::log_probs(&out, &a.squeeze_dim(1).to_kind(Kind::Int64)),
                    Head::Gaussian { .. } => crate::torch::gaussian_log_prob(&out, &log_std, &a),
                };
                let ratio = (logp - col(&b.logp, &i)).exp();
                let a = col(&b.adv, &i);
                let pg = -(&ratio * &a).min_other(&(ratio.clamp(1.0 - s.clip, 1.0 + s.clip) * &a));
                let v = net::forward(&critic, &x).squeeze_dim(1);
                let (r, v_old) = (col(&b.ret, &i), col(&b.values, &i));
                let v_clipped = &v_old + (&v - &v_old).clamp(-s.clip, s.clip);
                let v_loss = (&v - &r).square().max_other(&(v_clipped - &r).square());
                let loss = pg.mean(Kind::Float) + v_loss.mean(Kind::Float) * 0.25;
                opt.zero_grad();
                loss.backward();
                opt.clip_grad_norm(s.max_grad_norm);
                opt.step(s.lr);
            }
        }
        params.iter().flat_map(|p| to_vec(&p.detach().flatten(0, -1))).collect()
    }

    #[test]
    fn members_updated_together_match_each_updated_alone() {
        members_match_alone(Head::Categorical);
    }

    #[test]
    fn gaussian_members_updated_together_match_each_updated_alone() {
        members_match_alone(Head::Gaussian { dims: 3 });
    }

    fn members_match_alone(head: Head) {
        let mut rng = Rng::seed_from_u64(7);
        let mut acs = ActorCritics::new(4, &SIZES, &CRITIC, head, &mut rng);
        let before: Vec<(Mlp, Mlp)> = (0..4).map(|k| acs.member(k)).collect();
        let bits0 = acs.bits(3);
        // Different row counts and minibatch sizes (so different numbers of minibatches, a
        // short last one), and a member with no rows.
        let batches = [
            batch(23, 2, head, &mut rng),
            batch(7, 3, head, &mut rng),
            batch(40, 17, head, &mut rng),
            batch(0, 1, head, &mut rng),
        ];
        acs.update(&batches, &step());
        for k in 0..3 {
            let want = reference(&before[k].0, &before[k].1, head, &batches[k], &step());
            let got: Vec<f32> = acs.bits(k).into_iter().map(f32::from_bits).collect();
            let worst = want.iter().zip(&got).map(|(w, g)| (w - g).abs()).fold(0.0f32, f32::max);
            assert!(worst < 2e-5, "member {k}: largest difference {worst}");
            assert_ne!(acs.bits(k), before_bits(&before[k], head), "member {k} did not move");
            if head != Head::Categorical {
                // The log-std is learned: it moved from 0, and is what `log_std` reads.
                assert!(acs.log_std(k).iter().all(|x| *x != 0.0), "{:?}", acs.log_std(k));
                assert_eq!(acs.log_std(k), got[got.len() - 3..]);
            }
        }
        assert_eq!(acs.bits(3), bits0, "the member without rows changed");
        // Adam's step counts are each member's own: the member that has not stepped yet takes
        // its first step (bias corrections of step 1) while the others are at their tenth or more.
        let late = batch(9, 4, head, &mut rng);
        let none = || MemberBatch { minibatch: 1, ..MemberBatch::default() };
        let after_first: Vec<Vec<u32>> = (0..3).map(|k| acs.bits(k)).collect();
        acs.update(&[none(), none(), none(), late.clone()], &step());
        let want = reference(&before[3].0, &before[3].1, head, &late, &step());
        let got: Vec<f32> = acs.bits(3).into_iter().map(f32::from_bits).collect();
        let worst = want.iter().zip(&got).map(|(w, g)| (w - g).abs()).fold(0.0f32, f32::max);
        assert!(worst < 2e-5, "the late member: largest difference {worst}");
        assert_eq!((0..3).map(|k| acs.bits(k)).collect::<Vec<_>>(), after_first, "members without rows changed");
    }

    fn before_bits((actor, critic): &(Mlp, Mlp), head: Head) -> Vec<u32> {
        let log_std = vec![0.0f32; head.log_std_len()];
        actor
            .layers
            .iter()
            .chain(&critic.layers)
            .flat_map(|l| l.weight.iter().chain(&l.bias))
            .chain(&log_std)
            .map(|x| x.to_bits())
            .collect()
    }

    #[test]
    fn the_stacked_forward_is_each_members_network() {
        let mut rng = Rng::seed_from_u64(3);
        let acs = ActorCritics::new(3, &SIZES, &CRITIC, Head::Categorical, &mut rng);
        let x: Vec<f32> = (0..3 * 2 * 5).map(|_| rng.random_range(-1.0..1.0)).collect();
        for critic in [false, true] {
            let out = to_vec(&forward(&acs.layers(critic), &Tensor::from_slice(&x).view([3, 2, 5])));
            let width = if critic { 1 } else { 3 };
            for k in 0..3 {
                let (a, c) = acs.member(k);
                let want = (if critic { c } else { a }).forward_vec(&x[k * 10..(k + 1) * 10], 2);
                for (w, g) in want.iter().zip(&out[k * 2 * width..(k + 1) * 2 * width]) {
                    assert!((w - g).abs() < 1e-5, "member {k}: {w} against {g}");
                }
            }
        }
    }
}
