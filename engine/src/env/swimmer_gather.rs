//! SwimmerGather, the paper's MuJoCo experiment (section 4.2), rebuilt from the facts of rllab's
//! `SwimmerGatherEnv` on MuJoCo 3.17 (through `mujoco-rs`).
//!
//! A three-capsule swimmer in a viscous medium ([`MODEL_XML`]: timestep 0.001 s, Euler, fluid
//! density 4000 and viscosity 0.1, no contacts) collects green balls (+1) and avoids red ones
//! (-1) on a 14 x 14 arena. One environment step holds the two motor torques for [`FRAME_SKIP`]
//! (50) MuJoCo steps, 0.05 s, then recomputes the positions (`mj_forward`), as rllab does.
//!
//! - **Action**: 2 numbers, the torques of the two segment hinges divided by `torque_scale`
//!   (default 1: the action is the torque), clipped to [-[`CONTROL_LIMIT`], [`CONTROL_LIMIT`]] =
//!   [-50, 50] after scaling. `torque_scale=50` is rllab's `normalize` wrapper (the action's
//!   unit range [-1, 1] spans the motors' range) and what the experiment uses
//!   (`runner::SWIMMER_TORQUE_SCALE`): strokes need the full torque, and a unit-std policy learns
//!   them only when they are an action unit away. An action outside the action space (not 2
//!   finite numbers) is an idle move: both torques 0.
//! - **Observation** (33 numbers): `qpos` (5: x, y, heading, hinge 1, hinge 2), `qvel` (5), the
//!   swimmer's centre of mass (3: MuJoCo's `subtree_com` of the torso, the root body, as rllab's
//!   `get_body_com("torso")` reads it), then 10 green and 10 red sensor bins. The bins split the
//!   front half-circle (heading +- 90 degrees) into 10 sectors of 18 degrees, from the right
//!   (-90) to the left (+90); a bin holds `1 - d / 6` for the closest ball of its colour at
//!   distance `d <= 6` in its sector, 0 when there is none.
//! - **Balls**: `green` and `red` of them (defaults 22 and 0, the paper's first task; its others
//!   are 20/3 and 18/5), on distinct cells of rllab's grid: both coordinates `2 * k` for `k` in
//!   -3..=2 (so -6..=4), never the origin cell (at least 2 from the start). A ball is caught when
//!   the centre of mass comes within 1 of it (squared distance below 1).
//! - **Reward**: +1 per green ball caught, -1 per red one, nothing else by default. The
//!   parameter `inner_reward` (rllab's `coef_inner_rew`, 0 there and in the paper's tasks) adds
//!   that many times the swimmer's own reward of rllab's `SwimmerEnv`: the forward (+x) speed of
//!   the centre of mass over the step, minus `0.5 * 0.01 * |torque / 50|^2`. The episode terminates
//!   when every ball is caught and is truncated after `max_steps` steps (default 5000, 250 s of
//!   swimming: rllab's hierarchical-RL work on this task used 5000, and it is long enough to
//!   reach every cell of the arena).
//! - **Reset**: `qpos ~ N(0, 0.01^2)`, `qvel ~ N(0, 0.1^2)` per coordinate (rllab's reset noise),
//!   the balls drawn afresh; everything from the caller's generator, so a seed fixes an episode.
use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::sync::{Arc, OnceLock};

use mujoco_rs::prelude::{MjData, MjModel};
use rand::Rng as _;

use crate::env::{
    Environment, Rng, Step, check_max_steps, check_param_names, check_snapshot_len, parse_param, snapshot_count,
};
use crate::error::{Error, Result};
use crate::mlp::standard_normal;
use crate::space::{Action, ActionSpace};

/// The environment id.
pub const ID: &str = "swimmer-gather";
/// prr's MJCF of the swimmer (see the file's comment for how it follows rllab's).
pub const MODEL_XML: &str = include_str!("swimmer.xml");
/// Length of the observation.
pub const OBS_SIZE: usize = 33;
/// Length of `qpos` and of `qvel`.
pub const NQ: usize = 5;
/// Number of motors (the action's dimension).
pub const ACTION_DIM: usize = 2;
/// The torques are clipped to [-CONTROL_LIMIT, CONTROL_LIMIT] (the motors' `ctrlrange`).
pub const CONTROL_LIMIT: f64 = 50.0;
/// MuJoCo steps (of 0.001 s) per environment step.
pub const FRAME_SKIP: usize = 50;
/// Sensor bins per colour.
pub const SENSOR_BINS: usize = 10;
/// The sensors see this far.
pub const SENSOR_RANGE: f64 = 6.0;
/// The sensors' field of view (the front half-circle), radians.
pub const SENSOR_SPAN: f64 = PI;
/// A ball within this distance of the centre of mass is caught.
pub const CATCH_RANGE: f64 = 1.0;
/// Grid coordinates are `2 * k` for `k` in `-GRID_HALF..GRID_HALF`.
pub const GRID_HALF: i32 = 3;
/// Cells a ball can take: 6 x 6 minus the origin.
pub const CELLS: usize = 35;
/// The walls (drawn only: nothing touches them) and the largest coordinate a restored ball may have.
pub const WALL: f64 = 7.0;
/// Length of a [`snapshot`](Environment::snapshot) with `balls` balls: time, qpos, qvel, steps,
/// then `x, y, caught` per ball.
pub const fn snapshot_size(balls: usize) -> usize {
    2 + 2 * NQ + 3 * balls
}

/// Parameters (`green`, `red`, `max_steps`, `torque_scale`, `inner_reward`).
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    /// Green balls (+1 each).
    pub green: usize,
    /// Red balls (-1 each).
    pub red: usize,
    /// Steps after which an episode is truncated.
    pub max_steps: usize,
    /// Torque per action unit: the torque applied is `action * torque_scale`, clipped to +-50.
    pub torque_scale: f64,
    /// Weight of the swimmer's own reward (forward speed minus control cost) added to the
    /// balls' (rllab's `coef_inner_rew`; 0, the paper's, by default).
    pub inner_reward: f64,
}

impl Default for Config {
    /// The paper's first task: 22 green, 0 red; 5000 steps; the action is the torque; balls only.
    fn default() -> Self {
        Config { green: 22, red: 0, max_steps: 5000, torque_scale: 1.0, inner_reward: 0.0 }
    }
}

impl Config {
    /// The parameter names `from_params` accepts.
    pub const PARAMS: &'static [&'static str] = &["green", "red", "max_steps", "torque_scale", "inner_reward"];

    /// From string parameters; rejects unknown names and bad values, naming the parameter.
    pub fn from_params(p: &BTreeMap<String, String>) -> Result<Self> {
        check_param_names(p, Self::PARAMS)?;
        let d = Config::default();
        let cfg = Config {
            green: parse_param(p, "green")?.unwrap_or(d.green),
            red: parse_param(p, "red")?.unwrap_or(d.red),
            max_steps: parse_param(p, "max_steps")?.unwrap_or(d.max_steps),
            torque_scale: parse_param(p, "torque_scale")?.unwrap_or(d.torque_scale),
            inner_reward: parse_param(p, "inner_reward")?.unwrap_or(d.inner_reward),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks `max_steps`, `torque_scale` (in (0, 50]), `inner_reward` (finite, >= 0) and that
    /// there are 1..=[`CELLS`] balls.
    pub fn validate(&self) -> Result<()> {
        check_max_steps(self.max_steps)?;
        if !(self.inner_reward.is_finite() && self.inner_reward >= 0.0) {
            return Err(Error::param(
                "inner_reward",
                format!("must be a finite number >= 0 (the swimmer's own reward's weight), got {}", self.inner_reward),
            ));
        }
        if !(self.torque_scale > 0.0 && self.torque_scale <= CONTROL_LIMIT) {
            return Err(Error::param(
                "torque_scale",
                format!("must be in (0, {CONTROL_LIMIT}] (torque per action unit), got {}", self.torque_scale),
            ));
        }
        let n = self.green.saturating_add(self.red);
        if n == 0 || n > CELLS {
            let name = if self.red > self.green { "red" } else { "green" };
            return Err(Error::param(
                name,
                format!(
                    "green + red must be in 1..={CELLS} (the grid's free cells), got {} + {}",
                    self.green, self.red
                ),
            ));
        }
        Ok(())
    }

    /// Balls in all.
    pub fn balls(&self) -> usize {
        self.green + self.red
    }
}

/// One ball: where it is and whether it has been caught.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ball {
    /// Position.
    pub x: f64,
    /// Position.
    pub y: f64,
    /// Green (+1) or red (-1).
    pub green: bool,
    /// Caught this episode (gone from the arena).
    pub caught: bool,
}

/// rllab's `SwimmerEnv` reward for one step from centre-of-mass x `before` to `after` under
/// torques `ctrl`: the forward speed minus `0.5 * 0.01 * sum (ctrl / 50)^2`.
fn inner_reward(before: f64, after: f64, ctrl: [f64; ACTION_DIM]) -> f64 {
    let dt = FRAME_SKIP as f64 * 0.001;
    let cost = 0.5 * 0.01 * ctrl.iter().map(|c| (c / CONTROL_LIMIT).powi(2)).sum::<f64>();
    (after - before) / dt - cost
}

/// The compiled model, shared by every environment (MuJoCo never writes to it while stepping).
fn model() -> Result<Arc<MjModel>> {
    static MODEL: OnceLock<std::result::Result<Arc<MjModel>, String>> = OnceLock::new();
    MODEL
        .get_or_init(|| MjModel::from_xml_string(MODEL_XML).map(Arc::new).map_err(|e| e.to_string()))
        .clone()
        .map_err(|e| Error::Physics(format!("the swimmer model does not compile: {e}")))
}

/// The SwimmerGather environment; see the module documentation.
pub struct SwimmerGather {
    cfg: Config,
    data: MjData<Arc<MjModel>>,
    /// The green balls, then the red ones.
    balls: Vec<Ball>,
    steps: usize,
}

impl std::fmt::Debug for SwimmerGather {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SwimmerGather").field("cfg", &self.cfg).field("snapshot", &self.snapshot()).finish()
    }
}

impl SwimmerGather {
    /// A new environment at rest at the origin with no balls placed; call `reset` before stepping.
    /// Fails only if MuJoCo cannot compile [`MODEL_XML`], or if `cfg` fails [`Config::validate`].
    pub fn new(cfg: Config) -> Result<Self> {
        cfg.validate()?;
        let mut data = MjData::new(model()?);
        data.forward();
        let balls = vec![Ball { x: 0.0, y: 0.0, green: true, caught: true }; cfg.balls()];
        let mut env = SwimmerGather { cfg, data, balls, steps: 0 };
        env.colour_balls();
        Ok(env)
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The MuJoCo model (for tests that step it themselves).
    pub fn model(&self) -> Arc<MjModel> {
        model().expect("the model compiled when this environment was made")
    }

    /// `qpos`: x, y, heading (radians), the two hinge angles.
    pub fn qpos(&self) -> [f64; NQ] {
        self.data.qpos().try_into().expect("the swimmer has 5 position coordinates")
    }

    /// `qvel`.
    pub fn qvel(&self) -> [f64; NQ] {
        self.data.qvel().try_into().expect("the swimmer has 5 velocity coordinates")
    }

    /// The swimmer's centre of mass (the torso's subtree).
    pub fn com(&self) -> [f64; 3] {
        self.data.subtree_com()[1]
    }

    /// The balls: green first, then red.
    pub fn balls(&self) -> &[Ball] {
        &self.balls
    }

    /// Steps since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Puts the swimmer into `qpos`, `qvel` (time 0) and the balls where given, restarting the
    /// step count (for tests and demonstrations).
    ///
    /// # Panics
    /// If `balls` is not `green + red` long or lists a colour out of order (green first).
    pub fn set_state(&mut self, qpos: [f64; NQ], qvel: [f64; NQ], balls: &[Ball]) {
        assert_eq!(balls.len(), self.balls.len(), "{} balls expected", self.balls.len());
        for (i, b) in balls.iter().enumerate() {
            assert_eq!(b.green, i < self.cfg.green, "ball {i}: green balls come first");
        }
        self.put(0.0, qpos, qvel);
        self.balls.copy_from_slice(balls);
        self.steps = 0;
    }

    /// Sets time, qpos and qvel and recomputes the positions.
    fn put(&mut self, time: f64, qpos: [f64; NQ], qvel: [f64; NQ]) {
        self.data.reset();
        self.data.set_time(time);
        self.data.qpos_mut().copy_from_slice(&qpos);
        self.data.qvel_mut().copy_from_slice(&qvel);
        self.data.forward();
    }

    fn colour_balls(&mut self) {
        let green = self.cfg.green;
        for (i, b) in self.balls.iter_mut().enumerate() {
            b.green = i < green;
        }
    }

    /// Draws the balls onto distinct free cells of the grid.
    fn place_balls(&mut self, rng: &mut Rng) {
        let mut taken = Vec::with_capacity(self.balls.len());
        for b in &mut self.balls {
            let (x, y) = loop {
                let cell = (2 * rng.random_range(-GRID_HALF..GRID_HALF), 2 * rng.random_range(-GRID_HALF..GRID_HALF));
                if cell != (0, 0) && !taken.contains(&cell) {
                    break cell;
                }
            };
            taken.push((x, y));
            (b.x, b.y, b.caught) = (f64::from(x), f64::from(y), false);
        }
    }

    /// The 10 green and 10 red sensor bins, as the module documentation defines them.
    pub fn readings(&self) -> ([f64; SENSOR_BINS], [f64; SENSOR_BINS]) {
        let (mut green, mut red) = ([0.0f64; SENSOR_BINS], [0.0f64; SENSOR_BINS]);
        let [cx, cy, _] = self.com();
        let heading = self.data.qpos()[2];
        let bin_width = SENSOR_SPAN / SENSOR_BINS as f64;
        for b in self.balls.iter().filter(|b| !b.caught) {
            let (dx, dy) = (b.x - cx, b.y - cy);
            let dist = dx.hypot(dy);
            if dist > SENSOR_RANGE {
                continue;
            }
            let mut angle = (dy.atan2(dx) - heading).rem_euclid(2.0 * PI);
            if angle > PI {
                angle -= 2.0 * PI;
            }
            if angle.abs() > SENSOR_SPAN / 2.0 {
                continue;
            }
            let bin = (((angle + SENSOR_SPAN / 2.0) / bin_width) as usize).min(SENSOR_BINS - 1);
            let bins = if b.green { &mut green } else { &mut red };
            bins[bin] = bins[bin].max(1.0 - dist / SENSOR_RANGE);
        }
        (green, red)
    }

    /// Writes the observation into `obs`.
    ///
    /// # Panics
    /// If `obs` is not 33 long.
    pub fn observe(&self, obs: &mut [f32]) {
        assert_eq!(obs.len(), OBS_SIZE, "swimmer-gather observations are {OBS_SIZE} numbers");
        let (green, red) = self.readings();
        let parts = [self.data.qpos(), self.data.qvel(), &self.com()[..], &green[..], &red[..]];
        for (o, v) in obs.iter_mut().zip(parts.into_iter().flatten()) {
            *o = *v as f32;
        }
    }

    /// The torques an action asks for: times `torque_scale`, clipped to the control range; 0
    /// for an action outside the action space.
    pub fn controls(&self, action: &Action) -> [f64; ACTION_DIM] {
        match action {
            Action::Continuous(a) if a.len() == ACTION_DIM && a.iter().all(|v| v.is_finite()) => {
                [0, 1].map(|i| (f64::from(a[i]) * self.cfg.torque_scale).clamp(-CONTROL_LIMIT, CONTROL_LIMIT))
            }
            _ => [0.0; ACTION_DIM],
        }
    }

    /// Holds `ctrl` for [`FRAME_SKIP`] MuJoCo steps, then recomputes the positions.
    fn simulate(&mut self, ctrl: [f64; ACTION_DIM]) {
        self.data.ctrl_mut().copy_from_slice(&ctrl);
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        self.data.forward();
    }

    /// Catches every ball within [`CATCH_RANGE`] of the centre of mass; the reward for them.
    fn catch(&mut self) -> f32 {
        let [cx, cy, _] = self.com();
        let mut reward = 0.0;
        for b in self.balls.iter_mut().filter(|b| !b.caught) {
            if (b.x - cx).powi(2) + (b.y - cy).powi(2) < CATCH_RANGE * CATCH_RANGE {
                b.caught = true;
                reward += if b.green { 1.0 } else { -1.0 };
            }
        }
        reward
    }
}

impl Environment for SwimmerGather {
    fn observation_size(&self) -> usize {
        OBS_SIZE
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: ACTION_DIM }
    }

    fn reset(&mut self, rng: &mut Rng, obs: &mut [f32]) {
        self.place_balls(rng);
        let qpos = [(); NQ].map(|_| 0.01 * f64::from(standard_normal(rng)));
        let qvel = [(); NQ].map(|_| 0.1 * f64::from(standard_normal(rng)));
        self.put(0.0, qpos, qvel);
        self.steps = 0;
        self.observe(obs);
    }

    /// Torques (the action times `torque_scale`) beyond +-50 are clipped; an action that is not 2 finite numbers is an idle move
    /// (no torque: the swimmer drifts on). Stepping on after every ball is caught swims on with
    /// reward 0, terminating again.
    ///
    /// # Panics
    /// If `obs` is not 33 long.
    fn step(&mut self, action: &Action, _rng: &mut Rng, obs: &mut [f32]) -> Step {
        let ctrl = self.controls(action);
        // Where the swimmer starts the step, read only when the inner reward needs it.
        let before = (self.cfg.inner_reward > 0.0).then(|| self.com()[0]);
        self.simulate(ctrl);
        self.steps += 1;
        let mut reward = self.catch();
        if let Some(x) = before {
            reward += (self.cfg.inner_reward * inner_reward(x, self.com()[0], ctrl)) as f32;
        }
        let terminated = self.balls.iter().all(|b| b.caught);
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.observe(obs);
        Step { reward, terminated, truncated }
    }

    /// `[time, qpos (5), qvel (5), steps, then x, y, caught (0 or 1) per ball]`, green balls
    /// first. The random generator is the caller's (every draw happens in `reset`).
    fn snapshot(&self) -> Vec<f64> {
        let mut s = Vec::with_capacity(snapshot_size(self.balls.len()));
        s.push(self.data.time());
        s.extend_from_slice(self.data.qpos());
        s.extend_from_slice(self.data.qvel());
        s.push(self.steps as f64);
        for b in &self.balls {
            s.extend([b.x, b.y, f64::from(u8::from(b.caught))]);
        }
        s
    }

    /// Rejects a wrong length, non-finite physics, a negative time, a fractional or negative step
    /// count, a ball beyond the walls and a `caught` other than 0 or 1.
    fn restore(&mut self, state: &[f64]) -> Result<()> {
        check_snapshot_len(ID, state, snapshot_size(self.balls.len()))?;
        let bad = |reason: String| Err(Error::InvalidInput { field: "state".into(), reason });
        if let Some(i) = state[..1 + 2 * NQ].iter().position(|v| !v.is_finite()) {
            return bad(format!("entry {i} (time, qpos or qvel) is {}", state[i]));
        }
        if state[0] < 0.0 {
            return bad(format!("time must be >= 0, got {}", state[0]));
        }
        let steps = snapshot_count(state, 1 + 2 * NQ)?;
        let mut balls = self.balls.clone();
        for (i, (b, s)) in balls.iter_mut().zip(state[2 + 2 * NQ..].chunks_exact(3)).enumerate() {
            if !s[..2].iter().all(|v| v.is_finite() && v.abs() <= WALL) {
                return bad(format!("ball {i} at ({}, {}) is not within the walls (+-{WALL})", s[0], s[1]));
            }
            b.caught = match s[2] {
                0.0 => false,
                1.0 => true,
                other => return bad(format!("ball {i}: caught must be 0 or 1, got {other}")),
            };
            (b.x, b.y) = (s[0], s[1]);
        }
        let qpos: [f64; NQ] = state[1..1 + NQ].try_into().expect("length checked");
        let qvel: [f64; NQ] = state[1 + NQ..1 + 2 * NQ].try_into().expect("length checked");
        self.put(state[0], qpos, qvel);
        self.balls = balls;
        self.steps = steps;
        Ok(())
    }

    fn max_return(&self) -> Option<f32> {
        Some(self.cfg.green as f32)
    }

    /// A line of state, then the arena seen from above, 2 columns per unit: `#` the walls, `G` and
    /// `R` the balls left, `o` the swimmer's body, `@` its head (the front of the torso).
    fn render(&self) -> String {
        top_view(self)
    }
}

/// [`SwimmerGather::render`]'s picture.
fn top_view(env: &SwimmerGather) -> String {
    let (cols, rows) = (4 * WALL as usize + 1, 2 * WALL as usize + 1);
    let mut grid = vec![vec![' '; cols]; rows];
    let mut put = |x: f64, y: f64, c: char| {
        let (col, row) = (((x + WALL) * 2.0).round(), (WALL - y).round());
        if (0.0..cols as f64).contains(&col) && (0.0..rows as f64).contains(&row) {
            grid[row as usize][col as usize] = c;
        }
    };
    for b in env.balls.iter().filter(|b| !b.caught) {
        put(b.x, b.y, if b.green { 'G' } else { 'R' });
    }
    // Points along the three capsules, in each body's frame: x from `from` to `to`.
    let (xpos, xmat) = (env.data.xpos(), env.data.xmat());
    for (body, from, to) in [(1, 0.5, 1.5), (2, 0.0, -1.0), (3, 0.0, -1.0)] {
        for k in 0..=8 {
            let along = from + (to - from) * f64::from(k) / 8.0;
            let (x, y) = (xpos[body][0] + along * xmat[body][0], xpos[body][1] + along * xmat[body][3]);
            put(x, y, if body == 1 && k == 8 { '@' } else { 'o' });
        }
    }
    let mut out = String::new();
    let [cx, cy, _] = env.com();
    let left = |green: bool| env.balls.iter().filter(|b| b.green == green && !b.caught).count();
    out.push_str(&format!(
        "step={} com=({cx:.3}, {cy:.3}) heading={:.3} green left={}/{} red left={}/{}\n",
        env.steps,
        env.data.qpos()[2],
        left(true),
        env.cfg.green,
        left(false),
        env.cfg.red
    ));
    let wall_row: String = std::iter::repeat_n('#', cols + 2).collect();
    out.push_str(&wall_row);
    out.push('\n');
    for row in grid {
        out.push('#');
        out.extend(row);
        out.push_str("#\n");
    }
    out.push_str(&wall_row);
    out.push('\n');
    out
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    fn rng(seed: u64) -> Rng {
        Rng::seed_from_u64(seed)
    }

    fn env(green: usize, red: usize) -> SwimmerGather {
        SwimmerGather::new(Config { green, red, max_steps: 5000, ..Config::default() }).unwrap()
    }

    fn ball(x: f64, y: f64, green: bool) -> Ball {
        Ball { x, y, green, caught: false }
    }

    fn act(a: f32, b: f32) -> Action {
        Action::Continuous(vec![a, b])
    }

    /// Random torques in [-80, 80] (beyond the limits a third of the time) from `r`.
    fn random_action(r: &mut Rng) -> Action {
        act(r.random_range(-80.0..80.0), r.random_range(-80.0..80.0))
    }

    #[test]
    fn the_model_has_rllabs_settings() {
        let m = env(22, 0).model();
        let ffi = m.ffi();
        assert_eq!((ffi.nq, ffi.nv, ffi.nu, ffi.nbody, ffi.njnt, ffi.ngeom), (5, 5, 2, 4, 5, 3));
        let opt = m.opt();
        assert_eq!(opt.timestep, 0.001);
        assert_eq!(opt.integrator, mujoco_rs::mujoco_c::mjtIntegrator::mjINT_EULER as i32);
        assert_eq!((opt.density, opt.viscosity, opt.iterations), (4000.0, 0.1, 1000));
        assert_ne!(opt.disableflags & mujoco_rs::mujoco_c::mjtDisableBit::mjDSBL_WARMSTART as i32, 0);
        assert_eq!(m.actuator_ctrlrange(), &[[-50.0, 50.0], [-50.0, 50.0]]);
        let limit = 100f64.to_radians();
        assert_eq!(&m.jnt_range()[3..], &[[-limit, limit], [-limit, limit]]);
        assert!(m.geom_contype().iter().chain(m.geom_conaffinity()).all(|&c| c == 0), "no contacts");
    }

    #[test]
    fn physics_is_mujocos_own_stepping_bit_for_bit() {
        // A plain mj_step loop on a separately compiled copy of the same model, same controls.
        let mut e = env(20, 3);
        let mut r = rng(3);
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut r, &mut obs);
        let own = MjModel::from_xml_string(MODEL_XML).unwrap();
        let mut d = own.make_data();
        d.qpos_mut().copy_from_slice(&e.qpos());
        d.qvel_mut().copy_from_slice(&e.qvel());
        for step in 0..300 {
            let a = random_action(&mut r);
            e.step(&a, &mut r, &mut obs);
            let Action::Continuous(v) = &a else { unreachable!() };
            for (c, &v) in d.ctrl_mut().iter_mut().zip(v) {
                *c = f64::from(v).clamp(-50.0, 50.0);
            }
            for _ in 0..50 {
                d.step();
                assert_eq!(d.ncon(), 0, "no contacts");
            }
            d.forward();
            let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&e.qpos()), bits(d.qpos()), "qpos at step {step}");
            assert_eq!(bits(&e.qvel()), bits(d.qvel()), "qvel at step {step}");
            assert_eq!(bits(&e.com()), bits(&d.subtree_com()[1]), "centre of mass at step {step}");
            assert_eq!(&obs[..5], &d.qpos().iter().map(|&v| v as f32).collect::<Vec<_>>()[..]);
        }
        assert!((d.time() - 300.0 * 0.05).abs() < 1e-9, "50 steps of 0.001 s per env step: {}", d.time());
    }

    #[test]
    fn a_travelling_wave_swims_its_way_and_no_torque_stays_put() {
        // Full torques in a 0.25 Hz wave, hinge 2 a quarter period behind hinge 1 (or ahead),
        // for 10 s from rest: the viscous medium pushes the swimmer one way (or the other).
        // Measured: x = +0.340 (behind) and -0.481 (ahead); nothing moves without torque.
        let travel = |amplitude: f32, lag: f32| {
            let mut e = env(1, 0);
            e.set_state([0.0; NQ], [0.0; NQ], &[ball(4.0, 4.0, true)]);
            let mut obs = [0.0; OBS_SIZE];
            for t in 0..200 {
                let phase = t as f32 * 0.05 * 0.25 * 2.0 * std::f32::consts::PI;
                e.step(&act(amplitude * phase.sin(), amplitude * (phase - lag).sin()), &mut rng(0), &mut obs);
                assert!(obs.iter().all(|v| v.is_finite()));
            }
            e.com()
        };
        let quarter = std::f32::consts::FRAC_PI_2;
        let [x, y, _] = travel(50.0, quarter);
        assert!(x > 0.2 && y.abs() < 0.2, "hinge 2 behind: ({x}, {y})");
        let [x, y, _] = travel(50.0, -quarter);
        assert!(x < -0.3 && y.abs() < 0.2, "hinge 2 ahead: ({x}, {y})");
        assert_eq!(travel(0.0, quarter), [0.0; 3], "no torque, no motion");
    }

    #[test]
    fn sensors_see_hand_placed_balls() {
        let mut e = env(3, 2);
        let at_rest = [0.0; NQ];
        // Straight ahead (the torso points along +x) at distance 3: the middle-left bin, 1 - 3/6.
        // To the left at 90 degrees: the last bin. Behind, or beyond the range of 6: nothing.
        e.set_state(
            at_rest,
            at_rest,
            &[
                ball(3.0, 0.0, true),
                ball(-2.0, 0.0, true),
                ball(6.5, 0.0, true),
                ball(0.0, 3.0, false),
                ball(0.0, -7.0, false),
            ],
        );
        assert!(e.com().iter().all(|c| c.abs() < 1e-12), "the swimmer's centre of mass starts at the origin");
        let (green, red) = e.readings();
        let mut want_green = [0.0; SENSOR_BINS];
        want_green[5] = 0.5;
        let mut want_red = [0.0; SENSOR_BINS];
        want_red[9] = 0.5;
        assert_eq!((green, red), (want_green, want_red));
        // 45 degrees to the right at distance sqrt(18): bin 2 (-54..-36 degrees); the closer of
        // two balls in one bin counts.
        e.set_state(
            at_rest,
            at_rest,
            &[
                ball(3.0, -3.0, true),
                ball(4.0, -4.0, true),
                ball(5.5, 0.0, true),
                ball(4.0, 0.0, false),
                ball(2.0, 0.1, false),
            ],
        );
        let (green, red) = e.readings();
        assert!((green[2] - (1.0 - 18f64.sqrt() / 6.0)).abs() < 1e-12, "{green:?}");
        assert!((green[5] - (1.0 - 5.5 / 6.0)).abs() < 1e-12, "{green:?}");
        assert_eq!(green.iter().filter(|&&g| g > 0.0).count(), 2);
        assert!((red[5] - (1.0 - 0.1f64.hypot(2.0) / 6.0)).abs() < 1e-12, "{red:?}");
        // Turned left by 90 degrees: the ball at (0, 3) is now straight ahead, (3, 0) on the right.
        e.set_state(
            [0.0, 0.0, PI / 2.0, 0.0, 0.0],
            at_rest,
            &[
                ball(3.0, 0.0, true),
                ball(0.0, 3.0, true),
                ball(-1.0, -1.0, true),
                ball(-3.0, 0.0, false),
                ball(0.0, -3.0, false),
            ],
        );
        let (green, red) = e.readings();
        assert!((green[5] - 0.5).abs() < 1e-12 && (green[0] - 0.5).abs() < 1e-12, "{green:?}");
        assert_eq!(green.iter().filter(|&&g| g > 0.0).count(), 2);
        assert!((red[9] - 0.5).abs() < 1e-12 && red.iter().filter(|&&g| g > 0.0).count() == 1, "{red:?}");
        let mut obs = [0.0; OBS_SIZE];
        e.observe(&mut obs);
        assert_eq!(&obs[13..23], &green.map(|v| v as f32)[..]);
        assert_eq!(&obs[23..], &red.map(|v| v as f32)[..]);
        assert_eq!(obs[2], (PI / 2.0) as f32);
    }

    #[test]
    fn catches_within_range_and_terminates_when_all_are_caught() {
        let mut e = env(2, 1);
        let mut obs = [0.0; OBS_SIZE];
        // From rest without torque the swimmer stays at the origin.
        e.set_state([0.0; NQ], [0.0; NQ], &[ball(0.9, 0.0, true), ball(1.05, 0.0, true), ball(0.0, -0.95, false)]);
        let s = e.step(&act(0.0, 0.0), &mut rng(0), &mut obs);
        assert_eq!(s, Step { reward: 0.0, terminated: false, truncated: false }, "+1 -1");
        assert_eq!(e.balls().iter().map(|b| b.caught).collect::<Vec<_>>(), [true, false, true]);
        assert_eq!(obs[13..].iter().filter(|&&v| v > 0.0).count(), 1, "a caught ball is not seen");
        e.set_state([0.0; NQ], [0.0; NQ], &[ball(0.5, 0.5, true), ball(1.05, 0.0, true), ball(4.0, 0.0, false)]);
        assert_eq!(e.step(&act(0.0, 0.0), &mut rng(0), &mut obs).reward, 1.0);
        // The last ball brought within range by moving the swimmer: all caught, terminated.
        let mut b = e.balls().to_vec();
        b[2].caught = true;
        e.set_state([0.3, 0.0, 0.0, 0.0, 0.0], [0.0; NQ], &b);
        let s = e.step(&act(0.0, 0.0), &mut rng(0), &mut obs);
        assert_eq!(s, Step { reward: 1.0, terminated: true, truncated: false });
        assert_eq!(
            e.step(&act(0.0, 0.0), &mut rng(0), &mut obs),
            Step { reward: 0.0, terminated: true, truncated: false }
        );
    }

    #[test]
    fn inner_reward_adds_rllabs_swimmer_reward_and_nothing_else() {
        // The same wave from the same state with and without the inner reward: the physics and
        // the catches are the same; the difference, summed over the steps, is the weight times
        // (x travelled / 0.05 s - the control cost).
        let run = |inner_reward: f64| {
            let cfg = Config { green: 1, red: 1, inner_reward, ..Config::default() };
            let mut e = SwimmerGather::new(cfg).unwrap();
            e.set_state([0.0; NQ], [0.0; NQ], &[ball(0.6, 0.0, true), ball(4.0, 4.0, false)]);
            let (mut obs, start) = ([0.0; OBS_SIZE], e.com()[0]);
            let mut rewards = vec![];
            for t in 0..200 {
                let phase = t as f32 * 0.05 * 0.3 * 2.0 * std::f32::consts::PI;
                rewards
                    .push(e.step(&act(60.0 * phase.sin(), 50.0 * (phase - 0.5).sin()), &mut rng(0), &mut obs).reward);
            }
            (rewards, e.com()[0] - start, obs)
        };
        let (plain, x, obs) = run(0.0);
        assert_eq!(plain.iter().sum::<f32>(), 1.0, "only the green ball at 0.6");
        let (shaped, x2, obs2) = run(2.0);
        assert_eq!((x, obs), (x2, obs2), "the weight changes no physics");
        let added: f64 = shaped.iter().zip(&plain).map(|(s, p)| f64::from(s - p)).sum();
        // Torques clip at 50: hinge 1's 60 * sin costs as 50 where it clips.
        let cost: f64 = (0..200)
            .map(|t| {
                let phase = f64::from(t) * 0.05 * 0.3 * 2.0 * PI;
                let (a, b) = ((60.0 * phase.sin()).clamp(-50.0, 50.0), 50.0 * (phase - 0.5).sin());
                0.5 * 0.01 * ((a / 50.0).powi(2) + (b / 50.0).powi(2))
            })
            .sum();
        let want = 2.0 * (x / 0.05 - cost);
        assert!(x.abs() > 0.1, "the wave swims: {x}");
        assert!((added - want).abs() < 1e-3 * want.abs().max(1.0), "added {added}, want {want}");
    }

    /// `n` random steps with resets (see [`crate::env::random_walk`]).
    fn random_walk(e: &mut SwimmerGather, r: &mut Rng, obs: &mut [f32; OBS_SIZE], n: usize) -> Vec<f32> {
        crate::env::random_walk(e, r, obs, n, random_action)
    }

    #[test]
    fn a_seed_fixes_the_episode_and_balls_sit_on_the_grid() {
        let run = |seed: u64| {
            let mut e = SwimmerGather::new(Config { green: 18, red: 5, max_steps: 40, ..Config::default() }).unwrap();
            let mut r = rng(seed);
            let mut obs = [0.0; OBS_SIZE];
            e.reset(&mut r, &mut obs);
            let balls = e.balls().to_vec();
            let mut trace = obs.to_vec();
            trace.extend(random_walk(&mut e, &mut r, &mut obs, 100));
            (balls, trace)
        };
        let (balls, trace) = run(7);
        assert_eq!(run(7), (balls.clone(), trace.clone()));
        assert_ne!(run(8).1, trace);
        assert_eq!(trace.len(), 33 + 100 * 34 + 2 * 33, "truncated at 40 and 80");
        assert!(trace.iter().all(|v| v.is_finite()));
        assert_eq!(balls.iter().filter(|b| b.green).count(), 18);
        for (i, b) in balls.iter().enumerate() {
            assert!(!b.caught && (i < 18) == b.green);
            for c in [b.x, b.y] {
                assert!([-6.0, -4.0, -2.0, 0.0, 2.0, 4.0].contains(&c), "{b:?}");
            }
            assert!(b.x * b.x + b.y * b.y >= 4.0);
            assert!(balls[..i].iter().all(|o| (o.x, o.y) != (b.x, b.y)), "two balls on one cell");
        }
        // All 35 cells, every coordinate value of the grid used.
        let mut e = SwimmerGather::new(Config { green: 30, red: 5, max_steps: 5, ..Config::default() }).unwrap();
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(1), &mut obs);
        let mut cells: Vec<_> = e.balls().iter().map(|b| (b.x as i32, b.y as i32)).collect();
        cells.sort();
        cells.dedup();
        assert_eq!(cells.len(), CELLS);
        assert!(obs[..10].iter().all(|v| v.abs() < 0.5) && e.qpos() != [0.0; NQ], "reset noise");
    }

    #[test]
    fn snapshot_restore_continues_exactly() {
        for warmup in [0, 1, 37] {
            let cfg = Config { green: 20, red: 3, max_steps: 30, ..Config::default() };
            let mut e = SwimmerGather::new(cfg.clone()).unwrap();
            let mut r = rng(50 + warmup as u64);
            let mut obs = [0.0; OBS_SIZE];
            e.reset(&mut r, &mut obs);
            random_walk(&mut e, &mut r, &mut obs, warmup);
            let snap = e.snapshot();
            assert_eq!(snap.len(), snapshot_size(23));
            let mut fresh = SwimmerGather::new(cfg).unwrap();
            fresh.restore(&snap).unwrap();
            assert_eq!(fresh.snapshot(), snap);
            let mut seen = [0.0; OBS_SIZE];
            fresh.observe(&mut seen);
            assert_eq!(seen, obs);
            let (mut r1, mut r2) = (r.clone(), r.clone());
            let mut obs2 = obs;
            let a = random_walk(&mut e, &mut r1, &mut obs, 80);
            let b = random_walk(&mut fresh, &mut r2, &mut obs2, 80);
            assert_eq!(
                a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(e.snapshot(), fresh.snapshot(), "warmup={warmup}");
        }
    }

    #[test]
    fn restore_rejects_bad_states() {
        let mut e = env(1, 1);
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(2), &mut obs);
        let good = e.snapshot();
        assert_eq!(good.len(), 18);
        let mut bad_states = vec![vec![], good[..17].to_vec(), [&good[..], &[0.0]].concat()];
        for (i, v) in [
            (0, -1.0),
            (0, f64::NAN),
            (3, f64::INFINITY),
            (10, f64::NAN),
            (11, 2.5),
            (11, -1.0),
            (12, 7.5),
            (13, f64::NAN),
            (14, 0.5),
            (17, 2.0),
        ] {
            let mut s = good.clone();
            s[i] = v;
            bad_states.push(s);
        }
        for s in &bad_states {
            assert!(matches!(e.restore(s), Err(Error::InvalidInput { .. })), "{s:?} was accepted");
            assert_eq!(e.snapshot(), good, "a rejected state leaves the environment as it was");
        }
        let mut s = good.clone();
        (s[11], s[17]) = (12.0, 1.0);
        e.restore(&s).unwrap();
        assert_eq!((e.steps(), e.balls()[1].caught), (12, true));
    }

    #[test]
    fn torques_are_clipped_and_a_wrong_action_is_no_torque() {
        let trace = |a: &Action| {
            let mut e = env(1, 0);
            let mut obs = [0.0; OBS_SIZE];
            e.set_state([0.0, 0.0, 0.1, 0.2, -0.3], [0.1, 0.0, 0.0, 0.5, 0.0], &[ball(6.0, 6.0, true)]);
            e.step(a, &mut rng(0), &mut obs);
            e.snapshot()
        };
        assert_eq!(trace(&act(400.0, -51.0)), trace(&act(50.0, -50.0)));
        assert_ne!(trace(&act(49.0, -50.0)), trace(&act(50.0, -50.0)));
        let idle = trace(&act(0.0, 0.0));
        for a in
            [Action::Discrete(1), act(f32::NAN, 1.0), Action::Continuous(vec![1.0]), Action::Continuous(vec![1.0; 3])]
        {
            assert!(
                matches!(env(1, 0).check_action(&a), Err(Error::InvalidInput { ref field, .. }) if field == "action")
            );
            assert_eq!(trace(&a), idle, "{a:?}");
        }
        env(1, 0).check_action(&act(-80.0, 3.0)).unwrap();
        assert_eq!(env(1, 0).controls(&act(-80.0, 3.0)), [-50.0, 3.0]);
        let unit = SwimmerGather::new(Config { torque_scale: 50.0, ..Config::default() }).unwrap();
        assert_eq!(unit.controls(&act(-0.5, 1.5)), [-25.0, 50.0], "action units of 50 torque, clipped after");
        let trace_scaled = |scale: f64, a: &Action| {
            let mut e =
                SwimmerGather::new(Config { green: 1, red: 0, torque_scale: scale, ..Config::default() }).unwrap();
            let mut obs = [0.0; OBS_SIZE];
            e.set_state([0.0, 0.0, 0.1, 0.2, -0.3], [0.1, 0.0, 0.0, 0.5, 0.0], &[ball(6.0, 6.0, true)]);
            e.step(a, &mut rng(0), &mut obs);
            e.snapshot()
        };
        assert_eq!(trace_scaled(50.0, &act(0.5, -1.0)), trace(&act(25.0, -50.0)));
    }

    /// A fresh Gaussian policy (mean 0, std 1) bends the hinges to their limits either way, and
    /// drifts further as torques than in units of 50, whose clipped +-50 jitter goes nowhere
    /// (`--nocapture` prints both). The experiment was run with torques for this reason once;
    /// it now takes units of 50 ([`crate::runner::SWIMMER_TORQUE_SCALE`]): what a policy can
    /// learn matters more than where a random one drifts (`gait_sweep`, `continuous_ppo_learns_to_swim`).
    #[test]
    fn a_unit_gaussian_swims_further_as_torques_than_in_units_of_50() {
        let reach = |torque_scale: f64| {
            let mut e =
                SwimmerGather::new(Config { green: 1, red: 0, max_steps: 500, torque_scale, ..Config::default() })
                    .unwrap();
            let (mut r, mut obs) = (rng(3), [0.0; OBS_SIZE]);
            let (mut moved, mut bend) = (0.0f64, 0.0f64);
            for _ in 0..4 {
                e.reset(&mut r, &mut obs);
                let start = e.com();
                for _ in 0..500 {
                    let a = Action::Continuous(vec![standard_normal(&mut r), standard_normal(&mut r)]);
                    e.step(&a, &mut r, &mut obs);
                    bend = bend.max(e.qpos()[3].abs()).max(e.qpos()[4].abs());
                    moved = moved.max((e.com()[0] - start[0]).hypot(e.com()[1] - start[1]));
                }
            }
            (moved, bend)
        };
        let ((moved1, bend1), (moved50, bend50)) = (reach(1.0), reach(50.0));
        println!(
            "std-1 Gaussian actions, 4 x 500 steps: torque_scale=1 moves {moved1:.3}, bends {bend1:.3} rad; torque_scale=50 moves {moved50:.3}, bends {bend50:.3} rad"
        );
        assert!(bend1 > 1.7 && bend50 > 1.7, "both reach the 100-degree limits: {bend1} {bend50}");
        assert!(moved1 > 2.0 * moved50, "{moved1} {moved50}");
    }

    #[test]
    fn truncates_at_max_steps_and_checks_params() {
        let mut e = SwimmerGather::new(Config { green: 22, red: 0, max_steps: 3, ..Config::default() }).unwrap();
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(4), &mut obs);
        let flags: Vec<_> = (0..3).map(|_| e.step(&act(10.0, 10.0), &mut rng(0), &mut obs).truncated).collect();
        assert_eq!(flags, [false, false, true]);
        let p =
            |kv: &[(&str, &str)]| kv.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect::<BTreeMap<_, _>>();
        assert_eq!(
            Config::from_params(&p(&[])).unwrap(),
            Config { green: 22, red: 0, max_steps: 5000, torque_scale: 1.0, inner_reward: 0.0 }
        );
        assert_eq!(Config::from_params(&p(&[("torque_scale", "50")])).unwrap().torque_scale, 50.0);
        assert_eq!(Config::from_params(&p(&[("inner_reward", "0.5")])).unwrap().inner_reward, 0.5);
        assert_eq!(Config::from_params(&p(&[("green", "18"), ("red", "5")])).unwrap().balls(), 23);
        for (kv, name) in [
            (&[("green", "30"), ("red", "6")][..], "green"),
            (&[("green", "0"), ("red", "0")], "green"),
            (&[("green", "1"), ("red", "40")], "red"),
            (&[("red", "x")], "red"),
            (&[("max_steps", "0")], "max_steps"),
            (&[("torque_scale", "0")], "torque_scale"),
            (&[("torque_scale", "51")], "torque_scale"),
            (&[("torque_scale", "NaN")], "torque_scale"),
            (&[("inner_reward", "-1")], "inner_reward"),
            (&[("inner_reward", "inf")], "inner_reward"),
            (&[("keys", "3")], "keys"),
        ] {
            match Config::from_params(&p(kv)) {
                Err(Error::InvalidParameter { name: got, .. }) => assert_eq!(got, name, "{kv:?}"),
                other => panic!("{kv:?}: {other:?}"),
            }
        }
        let mut made = crate::env::EnvSpec::new(ID).with("green", 20).with("red", 3).make().unwrap();
        assert_eq!((made.observation_size(), made.action_space()), (33, ActionSpace::Continuous { dim: 2 }));
        assert_eq!(made.max_return(), Some(20.0));
        made.reset(&mut rng(9), &mut obs);
        let picture = made.render();
        assert_eq!(picture.matches('G').count(), 20, "{picture}");
        assert_eq!(picture.matches('R').count(), 3, "{picture}");
        assert_eq!(picture.matches('@').count(), 1, "{picture}");
        assert!(picture.contains("green left=20/20 red left=3/3"), "{picture}");
    }

    /// CPU time in seconds of `/proc/thread-self` or `/proc/self` (utime + stime, 100 ticks/s).
    fn cpu_seconds(of: &str) -> f64 {
        let stat = std::fs::read_to_string(format!("{of}/stat")).unwrap();
        let fields: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
        (fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap()) / 100.0
    }

    /// Environment steps per second, random torques, 18/5: `cargo test -p prr-engine --lib
    /// swimmer_gather::tests::speed -- --ignored --nocapture` (prr-engine builds at opt-level 3 in
    /// every profile). Per wall second, and per second of this thread's CPU time (one core).
    #[test]
    #[ignore = "a benchmark: run with --ignored --nocapture"]
    fn speed() {
        let mut e = env(18, 5);
        let mut r = rng(0);
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut r, &mut obs);
        let actions: Vec<_> = (0..1000).map(|_| random_action(&mut r)).collect();
        let n = 40_000;
        let (start, cpu) = (std::time::Instant::now(), cpu_seconds("/proc/thread-self"));
        for i in 0..n {
            let s = e.step(&actions[i % actions.len()], &mut r, &mut obs);
            if s.terminated || s.truncated {
                e.reset(&mut r, &mut obs);
            }
        }
        let (wall, cpu) = (start.elapsed().as_secs_f64(), cpu_seconds("/proc/thread-self") - cpu);
        println!(
            "swimmer-gather: {n} env steps (frame skip 50) in {wall:.2} s wall, {cpu:.2} s CPU: {:.0} env steps/s wall, {:.0} per CPU second",
            n as f64 / wall,
            n as f64 / cpu
        );
        assert!(cpu > 0.0);
    }

    #[test]
    fn ppo_runs_on_it_through_the_registry() {
        // What a job does with `env: swimmer-gather`: a PPO run on the continuous path.
        let env = crate::env::EnvSpec::new(ID).with("green", 18).with("red", 5).with("max_steps", 64);
        let task = crate::ppo::TaskEnv { name: "t3".into(), env };
        let cfg = crate::ppo::PpoConfig { num_envs: 2, num_steps: 128, ..crate::ppo::PpoConfig::default() };
        let t = crate::bench::time_training(&task, &cfg, crate::ppo::Budget::Steps(1024), 1).unwrap();
        assert!(t.steps >= 1024);
        assert!(t.episodes.len() >= 14, "64-step episodes: {}", t.episodes.len());
        for e in &t.episodes {
            assert_eq!(e.length, 64);
            assert!(e.ret.fract() == 0.0 && (-5.0..=18.0).contains(&e.ret), "{e:?}");
        }
    }

    /// The continuous PPO path learns on this body: with the swimming reward (`inner_reward=1`,
    /// 20 x the distance swum along +x per 0.05 s step) and actions in units of 50 torque (the
    /// experiment's), `PpoConfig::continuous()` on 22/0 with 100-step episodes for 40,960 steps
    /// (20 updates). Measured (`--nocapture` prints it): the mean return of the first 40 episodes
    /// 0.29, of the last 40 1.66 (the swimmer swims about 0.08 along +x in 5 s, where a fresh
    /// policy drifts). The thresholds ask for 60% of that gain: a broken Gaussian path (no
    /// gradient to the means or the log-std, wrong log-densities) stays at the start's level.
    #[test]
    fn continuous_ppo_learns_to_swim() {
        let env = crate::env::EnvSpec::new(ID)
            .with("max_steps", 100)
            .with("inner_reward", 1)
            .with("torque_scale", crate::runner::SWIMMER_TORQUE_SCALE);
        let task = crate::ppo::TaskEnv { name: "g22-r0".into(), env };
        let cfg = crate::ppo::PpoConfig::continuous();
        let t = crate::bench::time_training(&task, &cfg, crate::ppo::Budget::Steps(40_960), 0).unwrap();
        let mean = |e: &[crate::ppo::Episode]| e.iter().map(|e| e.ret).sum::<f32>() / e.len() as f32;
        let (first, last) = (mean(&t.episodes[..40]), mean(&t.episodes[t.episodes.len() - 40..]));
        println!("first 40 episodes {first:.2}, last 40 {last:.2} ({} episodes)", t.episodes.len());
        assert!(last > first + 0.8 && last > 1.0, "first {first}, last {last}");
    }

    /// The whole PPO loop (default config: rollouts and updates) on 18/5 with 1000-step episodes:
    /// `cargo test -p prr-engine --lib swimmer_gather::tests::ppo_speed -- --ignored --nocapture`.
    /// Per wall second, and per second of the process's CPU time (all its threads).
    #[test]
    #[ignore = "a benchmark: run with --ignored --nocapture"]
    fn ppo_speed() {
        let env = crate::env::EnvSpec::new(ID).with("green", 18).with("red", 5).with("max_steps", 1000);
        let task = crate::ppo::TaskEnv { name: "t3".into(), env };
        let cpu = cpu_seconds("/proc/self");
        let cfg = crate::ppo::PpoConfig::default();
        let t = crate::bench::time_training(&task, &cfg, crate::ppo::Budget::Steps(20_480), 1).unwrap();
        let cpu = cpu_seconds("/proc/self") - cpu;
        println!(
            "swimmer-gather PPO, {} envs x {} steps: {} env steps in {:.2} s wall, {cpu:.2} s CPU: {:.0} env steps/s wall, {:.0} per CPU second",
            cfg.num_envs,
            cfg.num_steps,
            t.steps,
            t.seconds,
            t.steps_per_sec(),
            t.steps as f64 / cpu
        );
        assert!(t.steps >= 20_480);
    }

    /// How fast can this swimmer swim? Open-loop travelling waves (torque amplitude 1 to 50,
    /// frequency f, hinge 2 lagging by `lag`) from rest for 25 s (500 steps): the distance the
    /// centre of mass covers. Measured: the best wave swims 0.26 at amplitude 1, 0.99 at 10,
    /// 2.75 at 50 (0.3 Hz, lag 30 degrees): strokes need the full torque.
    #[test]
    #[ignore = "a measurement: run with --ignored --nocapture"]
    fn gait_sweep() {
        for amplitude in [1.0f32, 3.0, 10.0, 25.0, 50.0] {
            let mut best = (0.0f64, 0.0f32, 0.0f32);
            for f in [0.05f32, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.7, 1.0, 1.5] {
                let mut row = String::new();
                for lag_deg in [30.0f32, 60.0, 90.0, 120.0, 150.0, 180.0] {
                    let lag = lag_deg.to_radians();
                    let mut e = env(1, 0);
                    e.set_state([0.0; NQ], [0.0; NQ], &[ball(40.0, 40.0, true)]);
                    let mut obs = [0.0; OBS_SIZE];
                    for t in 0..500 {
                        let phase = t as f32 * 0.05 * f * 2.0 * std::f32::consts::PI;
                        e.step(&act(amplitude * phase.sin(), amplitude * (phase - lag).sin()), &mut rng(0), &mut obs);
                    }
                    let [x, y, _] = e.com();
                    let d = x.hypot(y);
                    row += &format!(" {d:6.2}");
                    if d > best.0 {
                        best = (d, f, lag_deg);
                    }
                }
                println!("amplitude {amplitude}, f={f:4.2} Hz, lag 30..180: {row}");
            }
            println!("amplitude {amplitude}: best {:.2} in 25 s at {} Hz, lag {} deg", best.0, best.1, best.2);
        }
    }

    /// What a fresh policy (std-1 Gaussian torques) catches on 18/5 in episodes of each length:
    /// the chance of seeing any reward at all, before any learning. Measured, of 40 episodes:
    /// 4 catch a ball at 500 steps, 6 at 1000, 3 at 2000, 9 at 5000.
    #[test]
    #[ignore = "a measurement: run with --ignored --nocapture"]
    fn random_catches_by_episode_length() {
        for max_steps in [500usize, 1000, 2000, 5000] {
            let mut e = SwimmerGather::new(Config { green: 18, red: 5, max_steps, ..Config::default() }).unwrap();
            let (mut r, mut obs) = (rng(11), [0.0; OBS_SIZE]);
            let episodes = 40;
            let (mut any, mut green, mut red) = (0, 0.0f32, 0.0f32);
            for _ in 0..episodes {
                e.reset(&mut r, &mut obs);
                let (mut g, mut b) = (0.0, 0.0);
                loop {
                    let a = Action::Continuous(vec![standard_normal(&mut r), standard_normal(&mut r)]);
                    let s = e.step(&a, &mut r, &mut obs);
                    if s.reward > 0.0 {
                        g += s.reward
                    } else {
                        b -= s.reward
                    }
                    if s.terminated || s.truncated {
                        break;
                    }
                }
                any += usize::from(g + b > 0.0);
                green += g;
                red += b;
            }
            println!(
                "max_steps {max_steps}: {any}/{episodes} episodes catch a ball; per episode {:.3} green, {:.3} red",
                green / episodes as f32,
                red / episodes as f32
            );
        }
    }
}
