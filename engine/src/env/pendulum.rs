//! Pendulum-v1, exactly as Gymnasium defines it: the continuous-action environment of the fast
//! tests of the Gaussian path.
//!
//! A pendulum of mass 1 kg and length 1 m hangs from a motor; the action is the motor's torque,
//! one number, clipped to [-2, 2] N m (Gymnasium clips it inside `step` too, so a policy whose
//! Gaussian sample leaves the bounds still steps). The state `[theta, theta_dot]` (theta 0 is
//! upright) is integrated in f64 with Gymnasium's semi-implicit Euler step of 0.05 s under
//! g = 10 m/s^2, the angular velocity clipped to [-8, 8] rad/s:
//!
//! ```text
//! theta_dot' = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt, -8, 8)
//! theta'     = theta + theta_dot' dt
//! reward     = -(normalize(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2)   (of the state before)
//! ```
//!
//! with `normalize(x) = ((x + pi) mod 2 pi) - pi` (Python's floored modulo). The observation is
//! `[cos theta, sin theta, theta_dot]` as f32. A reset draws theta from [-pi, pi) and theta_dot
//! from [-1, 1) uniformly. The episode never terminates; it is truncated after `max_steps` (200,
//! Gymnasium's `TimeLimit` for Pendulum-v1). Returns lie in about [-1,600, 0]: a random policy
//! scores about -1,200 and a solved one about -150 to -200.
use std::f64::consts::PI;

use rand::Rng as _;

use crate::env::{Environment, Rng, Step, StepLimit, check_snapshot_len, snapshot_count};
use crate::error::{Error, Result};
use crate::space::{Action, ActionSpace};

/// The environment id.
pub const ID: &str = "pendulum";

/// Length of the observation.
pub const OBS_SIZE: usize = 3;
/// Gravity, m/s^2 (Gymnasium's default `g`).
pub const GRAVITY: f64 = 10.0;
/// Mass, kg.
pub const MASS: f64 = 1.0;
/// Length, m.
pub const LENGTH: f64 = 1.0;
/// Seconds per step.
pub const DT: f64 = 0.05;
/// The largest torque; actions are clipped to [-MAX_TORQUE, MAX_TORQUE].
pub const MAX_TORQUE: f32 = 2.0;
/// The largest angular velocity, rad/s.
pub const MAX_SPEED: f64 = 8.0;
/// Length of a [`snapshot`](Environment::snapshot): theta, theta_dot, steps.
pub const SNAPSHOT_SIZE: usize = 3;

/// Parameters: `max_steps` only (default 200, as Pendulum-v1).
pub type Config = StepLimit<200>;

/// The Pendulum environment; see the module documentation.
#[derive(Clone, Debug)]
pub struct Pendulum {
    cfg: Config,
    /// `[theta, theta_dot]`.
    state: [f64; 2],
    steps: usize,
}

/// Gymnasium's `angle_normalize`: `x` into [-pi, pi).
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Pendulum {
    /// A new environment; call `reset` before stepping.
    ///
    /// # Panics
    /// If `cfg` fails [`Config::validate`] (`from_params` never returns such a config).
    pub fn new(cfg: Config) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("pendulum: {e}");
        }
        Pendulum { cfg, state: [0.0; 2], steps: 0 }
    }

    /// The state `[theta, theta_dot]`.
    pub fn state(&self) -> [f64; 2] {
        self.state
    }

    /// Sets the state `[theta, theta_dot]` and restarts the step count (for tests).
    pub fn set_state(&mut self, state: [f64; 2]) {
        self.state = state;
        self.steps = 0;
    }

    /// Writes the observation `[cos theta, sin theta, theta_dot]` (as f32) into `obs`.
    ///
    /// # Panics
    /// If `obs` is not 3 long.
    pub fn observe(&self, obs: &mut [f32]) {
        assert_eq!(obs.len(), OBS_SIZE, "pendulum observations are {OBS_SIZE} numbers");
        let [theta, theta_dot] = self.state;
        obs.copy_from_slice(&[theta.cos() as f32, theta.sin() as f32, theta_dot as f32]);
    }

    /// The torque an action applies: its one number clipped to the bounds; anything else (a
    /// vector of another length, a non-finite number) is an idle move, torque 0.
    pub fn torque(action: &Action) -> f32 {
        match action {
            Action::Continuous(x) if x.len() == 1 && x[0].is_finite() => x[0].clamp(-MAX_TORQUE, MAX_TORQUE),
            _ => 0.0,
        }
    }

    /// The next state and the step's reward from `state` under torque `u` (already clipped).
    pub fn dynamics(state: [f64; 2], u: f32) -> ([f64; 2], f64) {
        let [theta, theta_dot] = state;
        let u = f64::from(u);
        let cost = angle_normalize(theta).powi(2) + 0.1 * theta_dot * theta_dot + 0.001 * u * u;
        let accel = 3.0 * GRAVITY / (2.0 * LENGTH) * theta.sin() + 3.0 / (MASS * LENGTH * LENGTH) * u;
        let new_theta_dot = (theta_dot + accel * DT).clamp(-MAX_SPEED, MAX_SPEED);
        ([theta + new_theta_dot * DT, new_theta_dot], -cost)
    }
}

impl Environment for Pendulum {
    fn observation_size(&self) -> usize {
        OBS_SIZE
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: 1 }
    }

    fn reset(&mut self, rng: &mut Rng, obs: &mut [f32]) {
        self.state = [rng.random_range(-PI..PI), rng.random_range(-1.0..1.0)];
        self.steps = 0;
        self.observe(obs);
    }

    /// The torque is the action clipped to [-2, 2] ([`Pendulum::torque`]: an action outside the
    /// space is an idle move).
    ///
    /// # Panics
    /// If `obs` is not 3 long.
    fn step(&mut self, action: &Action, _rng: &mut Rng, obs: &mut [f32]) -> Step {
        let (state, reward) = Self::dynamics(self.state, Self::torque(action));
        self.state = state;
        self.steps += 1;
        self.observe(obs);
        Step { reward: reward as f32, terminated: false, truncated: self.steps >= self.cfg.max_steps }
    }

    /// `[theta, theta_dot, steps]`.
    fn snapshot(&self) -> Vec<f64> {
        vec![self.state[0], self.state[1], self.steps as f64]
    }

    /// Rejects non-finite state variables, |theta_dot| above 8 and a fractional or negative step
    /// count.
    fn restore(&mut self, state: &[f64]) -> Result<()> {
        check_snapshot_len(ID, state, SNAPSHOT_SIZE)?;
        let bad = |reason: String| Err(Error::InvalidInput { field: "state".into(), reason });
        if let Some(i) = state[..2].iter().position(|v| !v.is_finite()) {
            return bad(format!("state variable {i} is {}", state[i]));
        }
        if state[1].abs() > MAX_SPEED {
            return bad(format!("theta_dot {} is beyond the largest speed {MAX_SPEED}", state[1]));
        }
        self.steps = snapshot_count(state, 2)?;
        self.state = [state[0], state[1]];
        Ok(())
    }

    /// Every step costs at least 0.
    fn max_return(&self) -> Option<f32> {
        Some(0.0)
    }

    /// One line of state and the pendulum's direction (0 degrees is upright).
    fn render(&self) -> String {
        let [theta, theta_dot] = self.state;
        format!(
            "theta={theta:.4} ({:.1} deg from upright) theta_dot={theta_dot:.4} step={}\n",
            angle_normalize(theta).to_degrees(),
            self.steps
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

    fn act(u: f32) -> Action {
        Action::Continuous(vec![u])
    }

    #[test]
    fn one_step_matches_hand_computed_gymnasium_equations() {
        // theta = 1, theta_dot = 0.5, u = 1.5 (Gymnasium's step by hand):
        // cost = 1^2 + 0.1 * 0.25 + 0.001 * 2.25 = 1.02725
        // theta_dot' = 0.5 + (15 sin 1 + 3 * 1.5) * 0.05 = 0.5 + (12.62206 + 4.5) * 0.05 = 1.356103
        // theta' = 1 + 1.356103 * 0.05 = 1.067805
        let mut e = Pendulum::new(Config::default());
        e.set_state([1.0, 0.5]);
        let mut obs = [0.0; OBS_SIZE];
        let s = e.step(&act(1.5), &mut rng(0), &mut obs);
        assert!((s.reward - -1.02725).abs() < 1e-6, "{}", s.reward);
        let [theta, theta_dot] = e.state();
        let expected_theta_dot = 0.5 + (15.0 * 1f64.sin() + 4.5) * 0.05;
        assert!((theta_dot - expected_theta_dot).abs() < 1e-12);
        assert!((theta_dot - 1.356103).abs() < 1e-6, "{theta_dot}");
        assert!((theta - 1.067805).abs() < 1e-6, "{theta}");
        assert_eq!(obs, [theta.cos() as f32, theta.sin() as f32, theta_dot as f32]);
        assert!(!s.terminated && !s.truncated);
    }

    #[test]
    fn torque_and_speed_are_clipped_and_angle_is_normalised() {
        // u = 5 acts as 2 (also in the cost: 0.001 * 4); theta = 3 pi normalises to -pi:
        // cost = pi^2 + 0.1 * 49 + 0.004.
        let mut e = Pendulum::new(Config::default());
        e.set_state([3.0 * PI, 7.0]);
        let s = e.step(&act(5.0), &mut rng(0), &mut [0.0; OBS_SIZE]);
        let expected = -(PI * PI + 4.9 + 0.004);
        assert!((f64::from(s.reward) - expected).abs() < 1e-5, "{} vs {expected}", s.reward);
        // 7 + (15 sin(3 pi) + 6) * 0.05 = 7.3 (sin 3 pi ~ 0).
        assert!((e.state()[1] - 7.3).abs() < 1e-9, "{:?}", e.state());
        // 7.9 + (15 sin 0.5 + 6) * 0.05 = 8.56, clipped to 8.
        e.set_state([0.5, 7.9]);
        e.step(&act(2.0), &mut rng(0), &mut [0.0; OBS_SIZE]);
        assert_eq!(e.state()[1], MAX_SPEED);
        assert_eq!(Pendulum::torque(&act(-9.0)), -2.0);
        assert_eq!(angle_normalize(PI), -PI);
        assert!((angle_normalize(-0.5) - -0.5).abs() < 1e-15);
    }

    #[test]
    fn truncates_at_200_and_never_terminates() {
        let mut e = Pendulum::new(Config::default());
        let (mut r, mut obs) = (rng(1), [0.0; OBS_SIZE]);
        e.reset(&mut r, &mut obs);
        for i in 1..=200 {
            let s = e.step(&act(0.3), &mut r, &mut obs);
            assert!(!s.terminated);
            assert_eq!(s.truncated, i == 200, "step {i}");
            assert!(s.reward <= 0.0 && s.reward > -17.0, "{}", s.reward);
        }
    }

    #[test]
    fn reset_range_and_determinism() {
        let (mut a, mut b) = (Pendulum::new(Config::default()), Pendulum::new(Config::default()));
        let (mut ra, mut rb) = (rng(7), rng(7));
        let (mut oa, mut ob) = ([0.0; OBS_SIZE], [0.0; OBS_SIZE]);
        let mut thetas = Vec::new();
        for _ in 0..200 {
            a.reset(&mut ra, &mut oa);
            b.reset(&mut rb, &mut ob);
            assert_eq!(oa, ob);
            let [theta, theta_dot] = a.state();
            assert!((-PI..PI).contains(&theta) && (-1.0..1.0).contains(&theta_dot));
            thetas.push(theta);
        }
        // The draws spread over the range.
        assert!(thetas.iter().any(|t| *t > 2.5) && thetas.iter().any(|t| *t < -2.5));
    }

    #[test]
    fn snapshot_restore_continues_exactly_and_rejects_bad_states() {
        let mut e = Pendulum::new(Config::default());
        let (mut r, mut obs) = (rng(3), [0.0; OBS_SIZE]);
        e.reset(&mut r, &mut obs);
        for i in 0..37 {
            e.step(&act((i as f32 * 0.37).sin() * 2.5), &mut r, &mut obs);
        }
        let snap = e.snapshot();
        let mut copy = Pendulum::new(Config::default());
        copy.restore(&snap).unwrap();
        let (mut o1, mut o2) = ([0.0; OBS_SIZE], [0.0; OBS_SIZE]);
        for i in 0..200 {
            let s1 = e.step(&act(i as f32 * 0.01), &mut r, &mut o1);
            let s2 = copy.step(&act(i as f32 * 0.01), &mut r, &mut o2);
            assert_eq!((s1, o1), (s2, o2));
        }
        for bad in [vec![0.0, 0.0], vec![f64::NAN, 0.0, 0.0], vec![0.0, 9.0, 0.0], vec![0.0, 0.0, 1.5]] {
            let before = copy.snapshot();
            assert!(matches!(copy.restore(&bad), Err(Error::InvalidInput { .. })), "{bad:?}");
            assert_eq!(copy.snapshot(), before);
        }
    }

    #[test]
    fn a_wrong_action_is_an_idle_move_and_params_are_checked() {
        for bad in [Action::Discrete(1), Action::Continuous(vec![1.0, 1.0]), act(f32::NAN)] {
            assert_eq!(Pendulum::torque(&bad), 0.0);
        }
        let e = EnvSpec::new(ID).make().unwrap();
        assert_eq!((e.observation_size(), e.action_space()), (3, ActionSpace::Continuous { dim: 1 }));
        assert!(e.check_action(&Action::Discrete(0)).is_err());
        let short = Config::from_params(&BTreeMap::from([("max_steps".into(), "5".into())])).unwrap();
        assert_eq!(short.max_steps, 5);
        for (k, v) in [("max_steps", "0"), ("max_steps", "x"), ("mass", "2")] {
            let p = BTreeMap::from([(k.to_string(), v.to_string())]);
            assert!(matches!(Config::from_params(&p), Err(Error::InvalidParameter { .. })), "{k}={v}");
        }
    }

    use crate::env::EnvSpec;
}
