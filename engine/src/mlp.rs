//! A plain-Rust multi-layer perceptron: the stored form of a module, the fast path for rollouts,
//! and the source of the ONNX export. Training copies it into `tch` and back.
use rand::Rng as _;
use serde::{Deserialize, Serialize};

use crate::env::Rng;

/// The nonlinearity between hidden layers (none after the last layer).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// Hyperbolic tangent, the paper's and the default.
    #[default]
    Tanh,
    /// max(0, x).
    Relu,
}

impl Activation {
    /// Applies the nonlinearity in place ([`tanh`] for `Tanh`).
    #[inline(always)]
    pub fn apply(self, xs: &mut [f32]) {
        match self {
            Activation::Tanh => xs.iter_mut().for_each(|x| *x = tanh(*x)),
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
        }
    }
}

/// One affine layer: `y = W x + b`, `W` stored row-major as `[output][input]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    /// Input width.
    pub input: usize,
    /// Output width.
    pub output: usize,
    /// `output * input` numbers, row-major.
    pub weight: Vec<f32>,
    /// `output` numbers.
    pub bias: Vec<f32>,
}

/// A fixed normalisation of a module's input, in front of its first layer:
/// `x_i -> clamp((x_i - mean_i) / std_i, -clip, clip)` in f32. Training fits it to the
/// observations the module was trained on (the running mean and `sqrt(var + 1e-8)` of
/// CleanRL's `NormalizeObservation`, clip 10) and freezes it with the module: it is part of
/// the module as much as its layers (artifact, ONNX export and serving all apply it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputNorm {
    /// Per-input mean.
    pub mean: Vec<f32>,
    /// Per-input standard deviation (positive).
    pub std: Vec<f32>,
    /// The normalised input is clamped to [-clip, clip] (positive).
    pub clip: f32,
}

impl InputNorm {
    /// Normalises rows of `mean.len()` numbers in place.
    pub fn apply(&self, x: &mut [f32]) {
        let width = self.mean.len().max(1);
        for row in x.chunks_mut(width) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = ((*v - m) / s).clamp(-self.clip, self.clip);
            }
        }
    }

    /// Checks it fits `input` numbers: lengths, finite means, positive finite stds and clip.
    pub fn validate(&self, input: usize) -> std::result::Result<(), String> {
        if self.mean.len() != input || self.std.len() != input {
            let (m, s) = (self.mean.len(), self.std.len());
            return Err(format!("input normalisation has {m} means and {s} stds for {input} inputs"));
        }
        if self.mean.iter().any(|m| !m.is_finite()) {
            return Err("input normalisation has a non-finite mean".into());
        }
        if self.std.iter().chain([&self.clip]).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("input normalisation has a std or clip that is not positive and finite".into());
        }
        Ok(())
    }
}

/// Affine layers with `activation` between them, after an optional input normalisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Layer>,
    /// The nonlinearity after every layer but the last.
    pub activation: Activation,
    /// The normalisation applied to the input before the first layer, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_norm: Option<InputNorm>,
}

impl Mlp {
    /// Orthogonal initialisation (as CleanRL's PPO): hidden layers with gain sqrt(2), the output
    /// layer with `out_gain`, zero biases. Deterministic for a given `rng` state.
    pub fn orthogonal(sizes: &[usize], out_gain: f32, activation: Activation, rng: &mut Rng) -> Self {
        assert!(sizes.len() >= 2, "an MLP needs an input and an output size");
        let n = sizes.len() - 1;
        let layers = (0..n)
            .map(|i| {
                let (input, output) = (sizes[i], sizes[i + 1]);
                let gain = if i + 1 == n { out_gain } else { std::f32::consts::SQRT_2 };
                Layer { input, output, weight: orthogonal_matrix(output, input, gain, rng), bias: vec![0.0; output] }
            })
            .collect();
        Mlp { layers, activation, input_norm: None }
    }

    /// Input width.
    pub fn input_size(&self) -> usize {
        self.layers.first().map_or(0, |l| l.input)
    }

    /// Output width.
    pub fn output_size(&self) -> usize {
        self.layers.last().map_or(0, |l| l.output)
    }

    /// Widths of the hidden layers.
    pub fn hidden_sizes(&self) -> Vec<usize> {
        self.layers.iter().take(self.layers.len().saturating_sub(1)).map(|l| l.output).collect()
    }

    /// Number of parameters.
    pub fn parameter_count(&self) -> usize {
        self.layers.iter().map(|l| l.weight.len() + l.bias.len()).sum()
    }

    /// Forward pass of `batch` rows of `x` (row-major `[batch][input]`) into `out`
    /// (`[batch][output]`, resized). `scratch` is reused between calls to avoid allocation.
    /// Compiled a second time for AVX2 and FMA, taken where the CPU has them (checked at run
    /// time; the same numbers either way): the rollout's forward pass is a third of a training
    /// run's time.
    pub fn forward(&self, x: &[f32], batch: usize, out: &mut Vec<f32>, scratch: &mut Scratch) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            #[allow(unsafe_code)]
            unsafe {
                self.forward_avx2(x, batch, out, scratch)
            };
            return;
        }
        self.forward_body(x, batch, out, scratch);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn forward_avx2(&self, x: &[f32], batch: usize, out: &mut Vec<f32>, scratch: &mut Scratch) {
        self.forward_body(x, batch, out, scratch);
    }

    #[inline(always)]
    fn forward_body(&self, x: &[f32], batch: usize, out: &mut Vec<f32>, scratch: &mut Scratch) {
        debug_assert_eq!(x.len(), batch * self.input_size());
        let Some((last, hidden)) = self.layers.split_last() else {
            return;
        };
        let (mut cur, mut next) = (std::mem::take(&mut scratch.a), std::mem::take(&mut scratch.b));
        cur.clear();
        cur.extend_from_slice(x);
        if let Some(norm) = &self.input_norm {
            norm.apply(&mut cur);
        }
        for layer in hidden {
            affine(layer, &cur, batch, &mut next);
            self.activation.apply(&mut next);
            std::mem::swap(&mut cur, &mut next);
        }
        affine(last, &cur, batch, out);
        (scratch.a, scratch.b) = (cur, next);
    }

    /// Convenience forward pass that allocates.
    pub fn forward_vec(&self, x: &[f32], batch: usize) -> Vec<f32> {
        let (mut out, mut scratch) = (Vec::new(), Scratch::default());
        self.forward(x, batch, &mut out, &mut scratch);
        out
    }
}

/// Reusable buffers for [`Mlp::forward`].
#[derive(Default, Debug, Clone)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// `dst = x W^T + b` for `batch` rows.
#[inline(always)]
fn affine(layer: &Layer, x: &[f32], batch: usize, dst: &mut Vec<f32>) {
    dst.clear();
    dst.resize(batch * layer.output, 0.0);
    for (row, y) in x.chunks_exact(layer.input).zip(dst.chunks_exact_mut(layer.output)).take(batch) {
        for (o, yo) in y.iter_mut().enumerate() {
            *yo = layer.bias[o] + dot(&layer.weight[o * layer.input..(o + 1) * layer.input], row);
        }
    }
}

/// Dot product with eight independent accumulators, so that the compiler vectorises it.
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] = x[k].mul_add(y[k], acc[k]);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s = x.mul_add(*y, s);
    }
    s
}

/// The hyperbolic tangent as a branch-free rational function of odd degree 13 over even degree
/// 6 (the approximation Eigen and XNNPACK use for f32), so that loops over it vectorise; libm's
/// `tanhf` goes through `expm1f` and took a quarter of a FetchTheKey run. Within 3e-7 of
/// `f64::tanh` everywhere (tested); exact 0 at 0, 0.9999998 in size beyond ±7.9, NaN stays NaN.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    // Beyond this bound the rational function leaves [-1, 1]; tanh there is 1 to f32 precision.
    const BOUND: f32 = 7.905_311;
    const ALPHA: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297_1e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const BETA: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let c = x.clamp(-BOUND, BOUND);
    let x2 = c * c;
    let mut p = ALPHA[6];
    for a in ALPHA[..6].iter().rev() {
        p = p.mul_add(x2, *a);
    }
    let mut q = BETA[3];
    for b in BETA[..3].iter().rev() {
        q = q.mul_add(x2, *b);
    }
    // Tiny inputs: tanh(x) = x to f32 precision, and the rational form would lose x's bits.
    if x.abs() < 4e-4 { x } else { (c * p) / q }
}

/// A standard normal sample (Box-Muller), from our own seeded RNG.
pub fn standard_normal(rng: &mut Rng) -> f32 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// A `rows x cols` matrix with orthonormal rows or columns (whichever are fewer), times `gain`.
fn orthogonal_matrix(rows: usize, cols: usize, gain: f32, rng: &mut Rng) -> Vec<f32> {
    // Gram-Schmidt on the `k = max(rows, cols)`-long vectors, `m = min(rows, cols)` of them.
    let (m, k) = (rows.min(cols), rows.max(cols));
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(m);
    while q.len() < m {
        let mut v: Vec<f64> = (0..k).map(|_| standard_normal(rng) as f64).collect();
        for u in &q {
            let p: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= p * b);
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-6 {
            v.iter_mut().for_each(|a| *a /= norm);
            q.push(v);
        }
    }
    let mut w = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            // rows <= cols: row r is q[r]; otherwise column c is q[c].
            let x = if rows <= cols { q[r][c] } else { q[c][r] };
            w[r * cols + c] = gain * x as f32;
        }
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn orthogonal_rows_are_orthonormal() {
        let mut rng = Rng::seed_from_u64(3);
        let w = orthogonal_matrix(4, 9, 1.0, &mut rng);
        for i in 0..4 {
            for j in 0..4 {
                let d = dot(&w[i * 9..i * 9 + 9], &w[j * 9..j * 9 + 9]);
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((d - want).abs() < 1e-5, "row {i}.{j} = {d}");
            }
        }
    }

    #[test]
    fn tanh_is_within_3e_7_of_f64_tanh() {
        // Every f32 from -10 to 10 at a step of 2^-12, and the edges and specials.
        let mut worst = (0.0f64, 0.0f32);
        for i in -40_960..=40_960 {
            let x = i as f32 / 4096.0;
            for x in [x, x + 1e-5, x * 1e-3] {
                let err = (f64::from(tanh(x)) - f64::from(x).tanh()).abs();
                if err > worst.0 {
                    worst = (err, x);
                }
            }
        }
        assert!(worst.0 <= 3e-7, "error {} at {}", worst.0, worst.1);
        assert_eq!(tanh(0.0), 0.0);
        for (x, want) in [(1e30, 1.0f32), (-1e30, -1.0), (f32::INFINITY, 1.0), (f32::NEG_INFINITY, -1.0)] {
            assert!((tanh(x) - want).abs() <= 3e-7, "tanh({x}) = {}", tanh(x));
        }
        assert!(tanh(f32::NAN).is_nan());
        // The slice form computes the same numbers as the scalar one.
        let mut xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) / 37.0).collect();
        let want: Vec<f32> = xs.iter().map(|x| tanh(*x)).collect();
        Activation::Tanh.apply(&mut xs);
        assert_eq!(xs, want);
    }

    #[test]
    fn affine_matches_a_plain_sum_for_every_width() {
        let mut rng = Rng::seed_from_u64(5);
        for (input, output) in [(1, 1), (3, 2), (8, 5), (27, 64), (64, 64), (65, 4), (33, 7)] {
            let weight: Vec<f32> = (0..input * output).map(|_| rng.random::<f32>() - 0.5).collect();
            let bias: Vec<f32> = (0..output).map(|_| rng.random::<f32>()).collect();
            let layer = Layer { input, output, weight, bias };
            let batch = 3;
            let x: Vec<f32> = (0..batch * input).map(|_| rng.random::<f32>() * 4.0 - 2.0).collect();
            let mut y = Vec::new();
            affine(&layer, &x, batch, &mut y);
            for b in 0..batch {
                for o in 0..output {
                    let want: f64 = f64::from(layer.bias[o])
                        + (0..input)
                            .map(|i| f64::from(layer.weight[o * input + i]) * f64::from(x[b * input + i]))
                            .sum::<f64>();
                    assert!((f64::from(y[b * output + o]) - want).abs() < 1e-5, "{input}x{output} row {b} output {o}");
                }
            }
        }
    }

    #[test]
    fn forward_matches_hand_computation() {
        let mlp = Mlp {
            layers: vec![
                Layer { input: 2, output: 2, weight: vec![1.0, 2.0, -1.0, 0.5], bias: vec![0.1, -0.2] },
                Layer { input: 2, output: 1, weight: vec![2.0, -3.0], bias: vec![0.5] },
            ],
            activation: Activation::Tanh,
            input_norm: None,
        };
        let x = [0.3f32, -0.4, 1.0, 2.0];
        let out = mlp.forward_vec(&x, 2);
        for b in 0..2 {
            let (x0, x1) = (x[2 * b], x[2 * b + 1]);
            let h0 = (x0 + 2.0 * x1 + 0.1).tanh();
            let h1 = (-x0 + 0.5 * x1 - 0.2).tanh();
            let y = 2.0 * h0 - 3.0 * h1 + 0.5;
            assert!((out[b] - y).abs() < 1e-6);
        }
    }

    #[test]
    fn input_norm_is_applied_before_the_first_layer() {
        let layer = Layer { input: 2, output: 1, weight: vec![1.0, 1.0], bias: vec![0.0] };
        let norm = InputNorm { mean: vec![1.0, -2.0], std: vec![2.0, 0.5], clip: 3.0 };
        let mlp = Mlp { layers: vec![layer], activation: Activation::Tanh, input_norm: Some(norm.clone()) };
        // (5 - 1) / 2 = 2 and (0 + 2) / 0.5 = 4, clipped to 3.
        assert_eq!(mlp.forward_vec(&[5.0, 0.0, 1.0, -2.0], 2), vec![5.0, 0.0]);
        assert!(norm.validate(2).is_ok());
        assert!(norm.validate(3).is_err());
        assert!(InputNorm { std: vec![1.0, 0.0], ..norm.clone() }.validate(2).is_err());
        assert!(InputNorm { clip: f32::NAN, ..norm }.validate(2).is_err());
    }
}
