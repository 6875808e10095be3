//! CartPole-v1, exactly as Gymnasium defines it.
//!
//! A pole hinged on a cart; push the cart left (action 0) or right (action 1) with 10 N to keep
//! the pole up. The state `[x, x_dot, theta, theta_dot]` is integrated in f64 with explicit Euler
//! steps of 0.02 s (Gymnasium's default "euler" kinematics) and observed as 4 f32. A reset draws
//! every state variable uniformly from [-0.05, 0.05). Every step gives reward 1, the terminating
//! one included; the episode terminates when |x| > 2.4 or |theta| > 12 degrees and is truncated
//! after `max_steps` (500) steps. Unlike Gymnasium's `TimeLimit`, which reports both flags when
//! the pole falls on the last allowed step, a terminating step is never also `truncated`.
//! Stepping again after termination (without a reset) gives reward 0, as in Gymnasium.

use rand::Rng as _;

use crate::env::{Environment, Rng, Step, StepLimit, check_snapshot_len, snapshot_count};
use crate::error::{Error, Result};
use crate::space::{Action, ActionSpace};

/// The environment id.
pub const ID: &str = "cartpole";

/// Length of the observation.
pub const OBS_SIZE: usize = 4;
/// Gravity, m/s^2.
pub const GRAVITY: f64 = 9.8;
/// Mass of the cart, kg.
pub const MASS_CART: f64 = 1.0;
/// Mass of the pole, kg.
pub const MASS_POLE: f64 = 0.1;
/// Half the pole's length, m.
pub const HALF_LENGTH: f64 = 0.5;
/// The push, N.
pub const FORCE_MAG: f64 = 10.0;
/// Seconds per step.
pub const TAU: f64 = 0.02;
/// |theta| above this (12 degrees, in radians) terminates.
pub const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
/// |x| above this terminates.
pub const X_THRESHOLD: f64 = 2.4;
/// Reset draws each state variable from [-RESET_BOUND, RESET_BOUND).
pub const RESET_BOUND: f64 = 0.05;
/// Length of a [`snapshot`](Environment::snapshot): the 4 state variables, steps, terminated.
pub const SNAPSHOT_SIZE: usize = 6;

/// Parameters: `max_steps` only (default 500, as CartPole-v1).
pub type Config = StepLimit<500>;

/// The CartPole environment; see the module documentation.
#[derive(Clone, Debug)]
pub struct CartPole {
    cfg: Config,
    /// `[x, x_dot, theta, theta_dot]`.
    state: [f64; 4],
    steps: usize,
    terminated: bool,
}

impl CartPole {
    /// A new environment; call `reset` before stepping.
    ///
    /// # Panics
    /// If `cfg` fails [`Config::validate`] (`from_params` never returns such a config).
    pub fn new(cfg: Config) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("cartpole: {e}");
        }
        CartPole { cfg, state: [0.0; 4], steps: 0, terminated: false }
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The state `[x, x_dot, theta, theta_dot]`.
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    /// Steps since the last reset (or `set_state`).
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Sets the state `[x, x_dot, theta, theta_dot]` and restarts the step count (for tests and
    /// demonstrations).
    pub fn set_state(&mut self, state: [f64; 4]) {
        self.state = state;
        self.steps = 0;
        self.terminated = false;
    }

    /// Writes the observation (the state as f32) into `obs`.
    ///
    /// # Panics
    /// If `obs` is not 4 long.
    pub fn observe(&self, obs: &mut [f32]) {
        assert_eq!(obs.len(), OBS_SIZE, "cartpole observations are {OBS_SIZE} numbers");
        for (o, &s) in obs.iter_mut().zip(self.state.iter()) {
            *o = s as f32;
        }
    }

    /// Whether `state` is out of bounds (the episode's end).
    pub fn out_of_bounds(state: &[f64; 4]) -> bool {
        let [x, _, theta, _] = *state;
        !(-X_THRESHOLD..=X_THRESHOLD).contains(&x) || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta)
    }

    /// One Euler step of the dynamics from `state` with the push of `action` (0 left, 1 right).
    pub fn dynamics(state: [f64; 4], action: usize) -> [f64; 4] {
        Self::pushed(state, if action == 1 { FORCE_MAG } else { -FORCE_MAG })
    }

    /// One Euler step of the dynamics from `state` with a push of `force` newtons.
    fn pushed(state: [f64; 4], force: f64) -> [f64; 4] {
        let [x, x_dot, theta, theta_dot] = state;
        let total_mass = MASS_CART + MASS_POLE;
        let polemass_length = MASS_POLE * HALF_LENGTH;
        let (sintheta, costheta) = theta.sin_cos();
        let temp = (force + polemass_length * theta_dot * theta_dot * sintheta) / total_mass;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * costheta * costheta / total_mass));
        let xacc = temp - polemass_length * thetaacc * costheta / total_mass;
        [x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc]
    }
}

impl Environment for CartPole {
    fn observation_size(&self) -> usize {
        OBS_SIZE
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }

    fn reset(&mut self, rng: &mut Rng, obs: &mut [f32]) {
        for s in &mut self.state {
            *s = rng.random_range(-RESET_BOUND..RESET_BOUND);
        }
        self.steps = 0;
        self.terminated = false;
        self.observe(obs);
    }

    /// An action other than `Discrete(0..2)` is an idle move: no push (the cart and the pole
    /// move on under gravity alone), an ordinary step otherwise. The trainer never sends one; a
    /// caller with actions from outside refuses them with `check_action` first, and a
    /// long-running daemon must not die of one it missed.
    ///
    /// # Panics
    /// If `obs` is not 4 long.
    fn step(&mut self, action: &Action, _rng: &mut Rng, obs: &mut [f32]) -> Step {
        let was_terminated = self.terminated;
        self.state = match action {
            Action::Discrete(a) if *a < 2 => Self::dynamics(self.state, *a),
            _ => Self::pushed(self.state, 0.0),
        };
        self.steps += 1;
        let terminated = Self::out_of_bounds(&self.state);
        self.terminated = terminated;
        let reward = if was_terminated { 0.0 } else { 1.0 };
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.observe(obs);
        Step { reward, terminated, truncated }
    }

    /// `[x, x_dot, theta, theta_dot, steps, terminated (0 or 1)]`.
    fn snapshot(&self) -> Vec<f64> {
        let [x, x_dot, theta, theta_dot] = self.state;
        vec![x, x_dot, theta, theta_dot, self.steps as f64, f64::from(u8::from(self.terminated))]
    }

    /// Rejects non-finite state variables, a fractional or negative step count, a `terminated`
    /// other than 0 or 1, and a terminated episode whose state is within the bounds.
    fn restore(&mut self, state: &[f64]) -> Result<()> {
        check_snapshot_len(ID, state, SNAPSHOT_SIZE)?;
        let bad = |reason: String| Err(Error::InvalidInput { field: "state".into(), reason });
        if let Some(i) = state[..4].iter().position(|v| !v.is_finite()) {
            return bad(format!("state variable {i} is {}", state[i]));
        }
        let steps = snapshot_count(state, 4)?;
        let terminated = match state[5] {
            0.0 => false,
            1.0 => true,
            other => return bad(format!("terminated must be 0 or 1, got {other}")),
        };
        let s = [state[0], state[1], state[2], state[3]];
        if terminated && !Self::out_of_bounds(&s) {
            return bad("terminated, but the cart and pole are within the bounds".into());
        }
        self.state = s;
        self.steps = steps;
        self.terminated = terminated;
        Ok(())
    }

    fn max_return(&self) -> Option<f32> {
        Some(self.cfg.max_steps as f32)
    }

    /// One line of state, then a 61-column track with the cart `C` and the pole's lean.
    fn render(&self) -> String {
        let [x, x_dot, theta, theta_dot] = self.state;
        let cols = 61usize;
        let pos = ((x + X_THRESHOLD) / (2.0 * X_THRESHOLD) * (cols - 1) as f64).round().clamp(0.0, (cols - 1) as f64);
        let lean = if theta > 0.02 {
            '/'
        } else if theta < -0.02 {
            '\\'
        } else {
            '|'
        };
        let mut pole = vec![' '; cols];
        let mut track = vec!['-'; cols];
        pole[pos as usize] = lean;
        track[pos as usize] = 'C';
        format!(
            "x={x:.4} x_dot={x_dot:.4} theta={theta:.4} theta_dot={theta_dot:.4} step={}\n{}\n{}\n",
            self.steps,
            pole.into_iter().collect::<String>(),
            track.into_iter().collect::<String>()
        )
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use rand::SeedableRng;

    use super::*;

    fn rng(seed: u64) -> Rng {
        Rng::seed_from_u64(seed)
    }

    fn step(e: &mut CartPole, a: usize) -> Step {
        let mut obs = [0.0; OBS_SIZE];
        e.step(&Action::Discrete(a), &mut rng(0), &mut obs)
    }

    #[test]
    fn one_step_matches_hand_computed_dynamics() {
        // Computed with Gymnasium's formulas in float64:
        // temp = (F + ml th'^2 sin th) / M, th'' = (g sin th - cos th temp) / (l (4/3 - m cos^2 th / M)),
        // x'' = temp - ml th'' cos th / M, then Euler.
        let mut e = CartPole::new(Config::default());
        e.set_state([0.01, -0.02, 0.03, 0.04]);
        let mut obs = [0.0; OBS_SIZE];
        let s = e.step(&Action::Discrete(0), &mut rng(0), &mut obs);
        let expected = [0.009600000000000001, -0.21553901710278936, 0.030799999999999998, 0.34199522377603914];
        for (got, want) in e.state().iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        assert_eq!(obs, expected.map(|v| v as f32));
        assert_eq!(s, Step { reward: 1.0, terminated: false, truncated: false });
        // From rest, a push right: x'' = 9.7561, th'' = -14.6341 (= -(10/1.1) / (0.5 (4/3 - 0.1/1.1))).
        e.set_state([0.0; 4]);
        step(&mut e, 1);
        let want = [0.0, 0.1951219512195122, 0.0, -0.2926829268292683];
        for (got, want) in e.state().iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
    }

    #[test]
    fn terminates_by_angle() {
        let mut e = CartPole::new(Config::default());
        // Just inside the threshold and falling right.
        e.set_state([0.0, 0.0, THETA_THRESHOLD - 0.001, 1.0]);
        let s = step(&mut e, 1);
        assert!(s.terminated && !s.truncated);
        assert_eq!(s.reward, 1.0, "the terminating step is rewarded");
        assert!(e.state()[2] > THETA_THRESHOLD);
        assert_eq!(step(&mut e, 1).reward, 0.0, "stepping past the end gives nothing");
        e.set_state([0.0, 0.0, -THETA_THRESHOLD + 0.001, -1.0]);
        assert!(step(&mut e, 0).terminated);
        // Left alone the pole falls within the limit: always pushing right tips it over.
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(1), &mut obs);
        let mut n = 0;
        loop {
            n += 1;
            let s = step(&mut e, 1);
            if s.terminated {
                break;
            }
            assert!(n < 100);
        }
        assert!(e.state()[2].abs() > THETA_THRESHOLD);
        assert!(e.state()[0].abs() <= X_THRESHOLD);
        const { assert!(THETA_THRESHOLD > 0.2094 && THETA_THRESHOLD < 0.2095) };
    }

    #[test]
    fn terminates_by_position() {
        let mut e = CartPole::new(Config::default());
        e.set_state([2.39, 1.0, 0.0, 0.0]);
        let s = step(&mut e, 1);
        assert!(e.state()[0] > X_THRESHOLD);
        assert!(e.state()[2].abs() < THETA_THRESHOLD);
        assert!(s.terminated && !s.truncated);
        assert_eq!(s.reward, 1.0);
        e.set_state([-2.39, -1.0, 0.0, 0.0]);
        assert!(step(&mut e, 0).terminated);
        e.set_state([2.3, 1.0, 0.0, 0.0]);
        assert!(!step(&mut e, 0).terminated);
    }

    #[test]
    fn truncates_at_500() {
        let mut e = CartPole::new(Config::from_params(&BTreeMap::new()).unwrap());
        assert_eq!(e.max_return(), Some(500.0));
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(5), &mut obs);
        // A balancing controller (push toward where the pole leans, damped).
        let mut ret = 0.0;
        for i in 1..=500 {
            let [x, x_dot, th, th_dot] = e.state();
            let a = usize::from(th + 0.5 * th_dot + 0.01 * x + 0.05 * x_dot > 0.0);
            let s = step(&mut e, a);
            ret += s.reward;
            assert!(!s.terminated, "fell at step {i}");
            assert_eq!(s.truncated, i == 500, "step {i}");
        }
        assert_eq!(ret, 500.0);
        let mut short = CartPole::new(Config { max_steps: 3 });
        short.reset(&mut rng(5), &mut obs);
        assert!(!step(&mut short, 0).truncated);
        assert!(!step(&mut short, 1).truncated);
        assert!(step(&mut short, 0).truncated);
    }

    #[test]
    fn reset_range_and_determinism() {
        let run = |seed: u64| {
            let mut e = CartPole::new(Config::default());
            let mut r = rng(seed);
            let mut obs = [0.0; OBS_SIZE];
            let mut trace = Vec::new();
            e.reset(&mut r, &mut obs);
            for _ in 0..300 {
                trace.extend_from_slice(&obs);
                let s = e.step(&Action::Discrete(r.random_range(0..2)), &mut r, &mut obs);
                if s.terminated || s.truncated {
                    e.reset(&mut r, &mut obs);
                    assert!(obs.iter().all(|v| v.abs() <= 0.05));
                }
            }
            trace
        };
        assert_eq!(run(11), run(11));
        assert_ne!(run(11), run(12));
        let mut e = CartPole::new(Config::default());
        let mut r = rng(0);
        let mut obs = [0.0; OBS_SIZE];
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for _ in 0..1000 {
            e.reset(&mut r, &mut obs);
            for v in e.state() {
                assert!((-0.05..0.05).contains(&v));
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        assert!(lo < -0.049 && hi > 0.049);
        assert_eq!(e.steps(), 0);
        assert!(e.render().contains('C'));
    }

    /// Random pushes from `r` for `n` steps, resetting after every episode (see
    /// [`crate::env::random_walk`]).
    fn random_walk(e: &mut CartPole, r: &mut Rng, obs: &mut [f32; OBS_SIZE], n: usize) -> Vec<f32> {
        crate::env::random_walk(e, r, obs, n, |r| Action::Discrete(r.random_range(0..2)))
    }

    #[test]
    fn snapshot_restore_continues_exactly() {
        for warmup in [0, 1, 13, 700] {
            let mut e = CartPole::new(Config::default());
            let mut r = rng(90 + warmup as u64);
            let mut obs = [0.0; OBS_SIZE];
            e.reset(&mut r, &mut obs);
            random_walk(&mut e, &mut r, &mut obs, warmup);
            let snap = e.snapshot();
            assert_eq!(snap.len(), SNAPSHOT_SIZE);
            let mut fresh = CartPole::new(Config::default());
            fresh.restore(&snap).unwrap();
            assert_eq!(fresh.snapshot(), snap);
            assert_eq!(fresh.state().map(f64::to_bits), e.state().map(f64::to_bits));
            let mut seen = [0.0; OBS_SIZE];
            fresh.observe(&mut seen);
            assert_eq!(seen, obs);
            let (mut r1, mut r2) = (r.clone(), r.clone());
            let mut obs2 = obs;
            let a = random_walk(&mut e.clone(), &mut r1, &mut obs, 600);
            let b = random_walk(&mut fresh, &mut r2, &mut obs2, 600);
            assert_eq!(a, b, "warmup={warmup}");
        }
        // A terminated episode, stepped on without a reset, keeps giving 0 after a restore.
        let mut e = CartPole::new(Config::default());
        e.set_state([0.0, 0.0, THETA_THRESHOLD - 0.001, 1.0]);
        assert!(step(&mut e, 1).terminated);
        let mut fresh = CartPole::new(Config::default());
        fresh.restore(&e.snapshot()).unwrap();
        assert_eq!(step(&mut fresh, 1).reward, 0.0);
    }

    #[test]
    fn restore_rejects_bad_states() {
        let mut e = CartPole::new(Config::default());
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(2), &mut obs);
        let good = e.snapshot();
        let mut bad_states = vec![vec![], good[..5].to_vec(), [&good[..], &[0.0]].concat()];
        for (i, v) in [(0, f64::NAN), (3, f64::NEG_INFINITY), (4, -1.0), (4, 2.5), (5, 0.5), (5, 2.0)] {
            let mut s = good.clone();
            s[i] = v;
            bad_states.push(s);
        }
        // Terminated with the pole upright.
        bad_states.push(vec![0.0, 0.0, 0.0, 0.0, 3.0, 1.0]);
        for s in &bad_states {
            assert!(matches!(e.restore(s), Err(Error::InvalidInput { .. })), "{s:?} was accepted");
            assert_eq!(e.snapshot(), good, "a rejected state leaves the environment as it was");
        }
        e.restore(&[0.0, 0.0, 0.5, 0.0, 7.0, 1.0]).unwrap();
        assert_eq!(e.steps(), 7);
    }

    #[test]
    fn a_wrong_action_is_an_idle_move() {
        let mut e = CartPole::new(Config::default());
        let start = [0.01, 0.02, 0.03, 0.04];
        for (i, a) in
            [Action::Discrete(2), Action::Discrete(usize::MAX), Action::Continuous(vec![1.0])].iter().enumerate()
        {
            assert!(matches!(e.check_action(a), Err(Error::InvalidInput { ref field, .. }) if field == "action"));
            e.set_state(start);
            let mut obs = [0.0; OBS_SIZE];
            let s = e.step(a, &mut rng(0), &mut obs);
            assert_eq!((s.reward, s.terminated, s.truncated), (1.0, false, false), "{a:?}");
            assert_eq!(e.state(), CartPole::pushed(start, 0.0), "case {i}: no push");
            assert_ne!(e.state(), CartPole::dynamics(start, 0));
            assert_ne!(e.state(), CartPole::dynamics(start, 1));
        }
        e.check_action(&Action::Discrete(1)).unwrap();
    }

    #[test]
    fn params_are_checked() {
        let p = |k: &str, v: &str| BTreeMap::from([(k.to_string(), v.to_string())]);
        assert_eq!(Config::from_params(&p("max_steps", "200")).unwrap().max_steps, 200);
        let at_most = crate::env::MAX_EPISODE_STEPS.to_string();
        assert_eq!(Config::from_params(&p("max_steps", &at_most)).unwrap().max_steps, crate::env::MAX_EPISODE_STEPS);
        for (k, v) in [("max_steps", "0"), ("max_steps", "x"), ("max_steps", "100001"), ("keys", "1")] {
            match Config::from_params(&p(k, v)) {
                Err(Error::InvalidParameter { name, .. }) => assert_eq!(name, k),
                other => panic!("{k}={v}: {other:?}"),
            }
        }
        let e = crate::env::EnvSpec::new(ID).make().unwrap();
        assert_eq!(e.observation_size(), 4);
        assert_eq!(e.action_space(), ActionSpace::Discrete { n: 2 });
    }
}
