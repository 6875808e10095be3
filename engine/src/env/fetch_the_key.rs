//! FetchTheKey, the grid world of the paper's section 4.1.
//!
//! # Layout
//!
//! `k` keys (1 to 5) make `k + 2` rooms of 5x5 free cells in one row, left to right: the start
//! room (room 0), the key rooms 1..=k and the goal room (room k+1). Rooms are separated by
//! 1-cell walls and surrounded by an outer wall, so the map is `6 (k + 2) + 1` cells wide and 7
//! high; room `r` spans x in `6r+1..=6r+5`, y in `1..=5`. Between room `r` and room `r + 1` the
//! wall at x = `6r + 6` has a single door cell at y = 3 ("door `r`"). Door `r` lets the agent
//! through iff it holds at least `r` keys: door 0 (start room to key room 1) is always open, the
//! door into key room `i + 1` opens with key `i`, the door into the goal room with all `k` keys.
//! Key `i` lies in room `i`, so keys are necessarily picked up in order.
//!
//! On reset the agent stands on a uniformly random cell of the start room, key `i` on a uniformly
//! random cell of key room `i`, and the goal is always the centre of the goal room
//! (x = `6(k+1)+3`, y = 3).
//!
//! # Actions and rewards
//!
//! `Discrete { n: 4 }`: 0 up (y - 1), 1 down (y + 1), 2 left (x - 1), 3 right (x + 1). Moving into
//! a wall or a locked door leaves the agent in place (the step still counts). Entering the cell of
//! the next key picks it up for +2; entering the goal gives +10 and ends the episode
//! (`terminated`). There is no other reward. When the step count reaches `max_steps` without
//! termination the step is `truncated`. With `scale_rewards` (the default) every reward is
//! multiplied by `10 / (2k + 10)`, so the best episode returns 10, as in the paper.
//!
//! # Observation
//!
//! [`OBS_SIZE`] = 27 numbers:
//!
//! | index | value |
//! | --- | --- |
//! | 0 | agent x / [`POS_SCALE_X`] (= 32) |
//! | 1 | agent y / [`POS_SCALE_Y`] (= 8) |
//! | 2 | keys held / [`MAX_KEYS`] (= 5) |
//! | 3..27 | the 24 cells within Chebyshev radius 2 of the agent, row by row (dy = -2..=2, then dx = -2..=2), the agent's own cell skipped |
//!
//! The position divisors are fixed constants, not the map size, so that a position means the same
//! thing whatever the number of keys (the maps share their left part); for 4 and 5 keys x / 32
//! exceeds 1 in the rightmost rooms.
//!
//! Each cell is one number (see [`code`]):
//!
//! | cell | value |
//! | --- | --- |
//! | free (also a key already taken) | 0.0 |
//! | wall, or outside the map | 1.0 |
//! | locked door (the agent's keys do not let it pass) | 0.75 |
//! | open door (the agent's keys let it pass) | 0.25 |
//! | the next key, not yet picked up | 0.5 |
//! | goal | -1.0 |
//!
//! Only the next key (key `held + 1`) is shown as a key; a later key, which can be seen through
//! the wall from the far side of the room before it, shows as a free cell, since it cannot be
//! reached before the next one is taken.
//!
//! # Speed
//!
//! The static map is computed once, padded with two rings of wall so that the observation window
//! needs no bounds checks; `step` and `reset` do not allocate.
use std::collections::BTreeMap;

use rand::Rng as _;

use crate::env::{
    Environment, Rng, Step, check_max_steps, check_param_names, check_snapshot_len, parse_param, snapshot_count,
};
use crate::error::{Error, Result};
use crate::space::{Action, ActionSpace};

/// The environment id.
pub const ID: &str = "fetch-the-key";

/// Length of the observation.
pub const OBS_SIZE: usize = 27;
/// The largest number of keys.
pub const MAX_KEYS: usize = 5;
/// The divisor of the agent's x in the observation (a constant, not the map width).
pub const POS_SCALE_X: f32 = 32.0;
/// The divisor of the agent's y in the observation (a constant, not the map height).
pub const POS_SCALE_Y: f32 = 8.0;
/// The unscaled reward for picking up a key.
pub const KEY_REWARD: f32 = 2.0;
/// The unscaled reward for reaching the goal.
pub const GOAL_REWARD: f32 = 10.0;
/// The best return of an episode with `scale_rewards`.
pub const SCALED_MAX_RETURN: f32 = 10.0;
/// The map height (every key count).
pub const HEIGHT: usize = 7;
/// The y of every door and of the goal.
pub const DOOR_Y: usize = 3;

/// Action 0: y - 1.
pub const UP: usize = 0;
/// Action 1: y + 1.
pub const DOWN: usize = 1;
/// Action 2: x - 1.
pub const LEFT: usize = 2;
/// Action 3: x + 1.
pub const RIGHT: usize = 3;

/// The numbers that encode one cell in the observation.
pub mod code {
    /// A free cell, or one whose key was taken.
    pub const FREE: f32 = 0.0;
    /// A wall, or outside the map.
    pub const WALL: f32 = 1.0;
    /// A door the agent's keys do not open.
    pub const LOCKED_DOOR: f32 = 0.75;
    /// A door the agent's keys open.
    pub const OPEN_DOOR: f32 = 0.25;
    /// The next key, not yet picked up.
    pub const KEY: f32 = 0.5;
    /// The goal.
    pub const GOAL: f32 = -1.0;
}

/// Width of the map for `keys` keys: `6 (keys + 2) + 1`.
pub fn map_width(keys: usize) -> usize {
    6 * (keys + 2) + 1
}

/// Parameters (`keys`, `max_steps`, `scale_rewards`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Config {
    /// Number of keys, 1..=5 (default 1); the map has `keys + 2` rooms.
    pub keys: usize,
    /// Steps after which an episode is truncated, 1..=[`MAX_EPISODE_STEPS`](crate::env::MAX_EPISODE_STEPS) (default
    /// `40 * (keys + 2)`).
    pub max_steps: usize,
    /// Multiply every reward by `10 / (2 keys + 10)` so that the best return is 10 (default true).
    pub scale_rewards: bool,
}

impl Default for Config {
    fn default() -> Self {
        Config::new(1)
    }
}

impl Config {
    /// The parameter names `from_params` accepts.
    pub const PARAMS: &'static [&'static str] = &["keys", "max_steps", "scale_rewards"];

    /// `keys` keys with the default step limit and scaled rewards.
    pub fn new(keys: usize) -> Self {
        Config { keys, max_steps: Self::default_max_steps(keys), scale_rewards: true }
    }

    /// The default step limit for `keys` keys: `40 * (keys + 2)`.
    pub fn default_max_steps(keys: usize) -> usize {
        40 * (keys + 2)
    }

    /// From string parameters; rejects unknown names and bad values, naming the parameter.
    pub fn from_params(p: &BTreeMap<String, String>) -> Result<Self> {
        check_param_names(p, Self::PARAMS)?;
        let keys = parse_param::<usize>(p, "keys")?.unwrap_or(1);
        // Checked before the default step limit is computed from it (it could overflow).
        Config { keys, ..Config::default() }.validate()?;
        let max_steps = parse_param::<usize>(p, "max_steps")?.unwrap_or(Self::default_max_steps(keys));
        let scale_rewards = parse_param::<bool>(p, "scale_rewards")?.unwrap_or(true);
        let cfg = Config { keys, max_steps, scale_rewards };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the ranges: `keys` in 1..=5, `max_steps` in 1..=[`MAX_EPISODE_STEPS`](crate::env::MAX_EPISODE_STEPS).
    pub fn validate(&self) -> Result<()> {
        if !(1..=MAX_KEYS).contains(&self.keys) {
            return Err(Error::param("keys", format!("must be in 1..={MAX_KEYS}, got {}", self.keys)));
        }
        check_max_steps(self.max_steps)
    }

    /// The factor applied to every reward: `10 / (2 keys + 10)` with scaling, else 1.
    pub fn reward_scale(&self) -> f64 {
        if self.scale_rewards { f64::from(SCALED_MAX_RETURN) / self.unscaled_max_return() } else { 1.0 }
    }

    fn unscaled_max_return(&self) -> f64 {
        f64::from(KEY_REWARD) * self.keys as f64 + f64::from(GOAL_REWARD)
    }
}

// Static cell kinds in the padded grid; door `r` is `DOOR + r`.
const FREE: u8 = 0;
const WALL: u8 = 1;
const GOAL: u8 = 2;
const DOOR: u8 = 3;
/// Rings of wall around the map in the padded grid (the observation radius).
const PAD: usize = 2;

/// The FetchTheKey environment; see the module documentation.
#[derive(Clone, Debug)]
pub struct FetchTheKey {
    cfg: Config,
    width: usize,
    /// Padded width: `width + 2 PAD`.
    pw: usize,
    /// The static map, `(HEIGHT + 2 PAD) * pw` cells, row-major, with `PAD` rings of wall.
    grid: Vec<u8>,
    /// Offsets of the 24 observed cells from the window's top-left corner in the padded grid.
    window: [usize; OBS_SIZE - 3],
    goal: (usize, usize),
    key_reward: f32,
    goal_reward: f32,
    agent: (usize, usize),
    /// `keys[i]` is key i's cell, for i in 1..=keys (index 0 unused).
    keys: [(usize, usize); MAX_KEYS + 1],
    held: usize,
    steps: usize,
}

impl FetchTheKey {
    /// A new environment; call `reset` before stepping.
    ///
    /// # Panics
    /// If `cfg` fails [`Config::validate`] (`from_params` never returns such a config).
    pub fn new(cfg: Config) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("fetch-the-key: {e}");
        }
        let k = cfg.keys;
        let width = map_width(k);
        let pw = width + 2 * PAD;
        let ph = HEIGHT + 2 * PAD;
        let mut grid = vec![WALL; pw * ph];
        for r in 0..k + 2 {
            for y in 1..=5 {
                for x in 6 * r + 1..=6 * r + 5 {
                    grid[(y + PAD) * pw + x + PAD] = FREE;
                }
            }
        }
        for r in 0..=k {
            grid[(DOOR_Y + PAD) * pw + 6 * r + 6 + PAD] = DOOR + r as u8;
        }
        let goal = (6 * (k + 1) + 3, DOOR_Y);
        grid[(goal.1 + PAD) * pw + goal.0 + PAD] = GOAL;
        let mut window = [0; OBS_SIZE - 3];
        let mut j = 0;
        for dy in 0..5 {
            for dx in 0..5 {
                if (dy, dx) != (2, 2) {
                    window[j] = dy * pw + dx;
                    j += 1;
                }
            }
        }
        let scale = cfg.reward_scale();
        let key_reward = (f64::from(KEY_REWARD) * scale) as f32;
        let goal_reward = (f64::from(GOAL_REWARD) * scale) as f32;
        let mut keys = [(0, 0); MAX_KEYS + 1];
        for (i, key) in keys.iter_mut().enumerate().take(k + 1).skip(1) {
            *key = (6 * i + 3, DOOR_Y);
        }
        FetchTheKey {
            cfg,
            width,
            pw,
            grid,
            window,
            goal,
            key_reward,
            goal_reward,
            agent: (3, DOOR_Y),
            keys,
            held: 0,
            steps: 0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }
    /// The map width, `6 (keys + 2) + 1`.
    pub fn width(&self) -> usize {
        self.width
    }
    /// The map height, 7.
    pub fn height(&self) -> usize {
        HEIGHT
    }
    /// The agent's cell `(x, y)`.
    pub fn agent(&self) -> (usize, usize) {
        self.agent
    }
    /// How many keys the agent holds.
    pub fn keys_held(&self) -> usize {
        self.held
    }
    /// Key `i`'s cell (1-based), whether taken or not; `None` outside 1..=keys.
    pub fn key_position(&self, i: usize) -> Option<(usize, usize)> {
        (1..=self.cfg.keys).contains(&i).then(|| self.keys[i])
    }
    /// The goal's cell.
    pub fn goal(&self) -> (usize, usize) {
        self.goal
    }
    /// Steps since the last reset (or `set_state`).
    pub fn steps(&self) -> usize {
        self.steps
    }
    /// The reward for one key, after scaling.
    pub fn key_reward(&self) -> f32 {
        self.key_reward
    }
    /// The reward for the goal, after scaling.
    pub fn goal_reward(&self) -> f32 {
        self.goal_reward
    }

    /// Whether the agent, holding its current keys, may stand on `(x, y)` (false outside the map).
    pub fn passable(&self, x: usize, y: usize) -> bool {
        x < self.width && y < HEIGHT && self.cell_passable(self.grid[self.pidx(x, y)])
    }

    /// Puts the episode into a chosen state: the agent on `agent` holding `keys_held` keys, key
    /// `i` on `keys[i - 1]`; the step count restarts at 0. For tests, demonstrations and scripted
    /// experts. Rejects (with [`Error::InvalidInput`]) a key outside a free cell of its room, more
    /// keys held than exist, and an agent on a wall, behind a door its keys do not open, on the
    /// next key or on the goal.
    pub fn set_state(&mut self, agent: (usize, usize), keys_held: usize, keys: &[(usize, usize)]) -> Result<()> {
        self.check_state(agent, keys_held, keys, false)?;
        let k = self.cfg.keys;
        self.agent = agent;
        self.held = keys_held;
        self.keys[1..=k].copy_from_slice(keys);
        self.steps = 0;
        Ok(())
    }

    /// The checks of [`set_state`](Self::set_state); `goal_ok` lets the agent stand on the goal
    /// (where a finished episode leaves it).
    fn check_state(
        &self,
        agent: (usize, usize),
        keys_held: usize,
        keys: &[(usize, usize)],
        goal_ok: bool,
    ) -> Result<()> {
        let k = self.cfg.keys;
        let bad = |field: &str, reason: String| Err(Error::InvalidInput { field: field.into(), reason });
        if keys.len() != k {
            return bad("keys", format!("expected {k} key positions, got {}", keys.len()));
        }
        if keys_held > k {
            return bad("keys_held", format!("at most {k}, got {keys_held}"));
        }
        for (i, &(x, y)) in keys.iter().enumerate() {
            let room = i + 1;
            if !(6 * room + 1..=6 * room + 5).contains(&x) || !(1..=5).contains(&y) {
                return bad("keys", format!("key {room} at ({x}, {y}) is not in room {room}"));
            }
        }
        let (x, y) = agent;
        if x >= self.width || y >= HEIGHT || self.grid[self.pidx(x, y)] == WALL {
            return bad("agent", format!("({x}, {y}) is not a free cell"));
        }
        // Room index of a free cell, or of the room left of a door.
        let room = (x - 1) / 6;
        let reachable = match self.grid[self.pidx(x, y)] {
            FREE | GOAL => room <= keys_held + 1,
            d => usize::from(d - DOOR) <= keys_held,
        };
        if !reachable {
            return bad("agent", format!("({x}, {y}) is behind a door that {keys_held} keys do not open"));
        }
        if agent == self.goal && !goal_ok {
            return bad("agent", "on the goal".into());
        }
        if keys_held < k && agent == keys[keys_held] {
            return bad("agent", format!("on key {}, which it has not picked up", keys_held + 1));
        }
        Ok(())
    }

    /// Writes the observation of the current state into `obs` (27 numbers, see the module doc).
    ///
    /// # Panics
    /// If `obs` is not [`OBS_SIZE`] long.
    pub fn observe(&self, obs: &mut [f32]) {
        assert_eq!(obs.len(), OBS_SIZE, "fetch-the-key observations are {OBS_SIZE} numbers");
        let (x, y) = self.agent;
        obs[0] = x as f32 / POS_SCALE_X;
        obs[1] = y as f32 / POS_SCALE_Y;
        obs[2] = self.held as f32 / MAX_KEYS as f32;
        // The window's top-left corner (x - 2, y - 2) in padded coordinates is (x, y).
        let corner = y * self.pw + x;
        let next_key = if self.held < self.cfg.keys {
            let (kx, ky) = self.keys[self.held + 1];
            self.pidx(kx, ky)
        } else {
            usize::MAX
        };
        for (o, &off) in obs[3..].iter_mut().zip(self.window.iter()) {
            let i = corner + off;
            *o = if i == next_key {
                code::KEY
            } else {
                match self.grid[i] {
                    FREE => code::FREE,
                    WALL => code::WALL,
                    GOAL => code::GOAL,
                    d if usize::from(d - DOOR) <= self.held => code::OPEN_DOOR,
                    _ => code::LOCKED_DOOR,
                }
            };
        }
    }

    #[inline]
    fn pidx(&self, x: usize, y: usize) -> usize {
        (y + PAD) * self.pw + x + PAD
    }

    #[inline]
    fn cell_passable(&self, cell: u8) -> bool {
        match cell {
            WALL => false,
            FREE | GOAL => true,
            d => usize::from(d - DOOR) <= self.held,
        }
    }
}

impl Environment for FetchTheKey {
    fn observation_size(&self) -> usize {
        OBS_SIZE
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 4 }
    }

    fn reset(&mut self, rng: &mut Rng, obs: &mut [f32]) {
        let a: usize = rng.random_range(0..25);
        self.agent = (1 + a % 5, 1 + a / 5);
        for i in 1..=self.cfg.keys {
            let c: usize = rng.random_range(0..25);
            self.keys[i] = (6 * i + 1 + c % 5, 1 + c / 5);
        }
        self.held = 0;
        self.steps = 0;
        self.observe(obs);
    }

    /// An action other than `Discrete(0..4)` is an idle move: the agent stays where it is and
    /// the step counts (towards `max_steps`), like a move into a wall. The trainer never sends
    /// one; a caller with actions from outside refuses them with `check_action` first, and a
    /// long-running daemon must not die of one it missed.
    ///
    /// # Panics
    /// If `obs` is not 27 long.
    fn step(&mut self, action: &Action, _rng: &mut Rng, obs: &mut [f32]) -> Step {
        // The agent never stands on the outer wall, so the neighbours exist.
        let (x, y) = self.agent;
        let target = match action {
            Action::Discrete(UP) => Some((x, y - 1)),
            Action::Discrete(DOWN) => Some((x, y + 1)),
            Action::Discrete(LEFT) => Some((x - 1, y)),
            Action::Discrete(RIGHT) => Some((x + 1, y)),
            _ => None,
        };
        let mut reward = 0.0;
        let mut terminated = false;
        if let Some((nx, ny)) = target
            && let cell = self.grid[self.pidx(nx, ny)]
            && self.cell_passable(cell)
        {
            self.agent = (nx, ny);
            if self.held < self.cfg.keys && self.agent == self.keys[self.held + 1] {
                self.held += 1;
                reward = self.key_reward;
            } else if cell == GOAL {
                reward = self.goal_reward;
                terminated = true;
            }
        }
        self.steps += 1;
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.observe(obs);
        Step { reward, terminated, truncated }
    }

    /// `[agent x, agent y, keys held, steps, key 1 x, key 1 y, ..., key k x, key k y]` (every
    /// key's cell, taken or not), `4 + 2 keys` numbers.
    fn snapshot(&self) -> Vec<f64> {
        let (x, y) = self.agent;
        let mut s = vec![x as f64, y as f64, self.held as f64, self.steps as f64];
        for &(kx, ky) in &self.keys[1..=self.cfg.keys] {
            s.extend_from_slice(&[kx as f64, ky as f64]);
        }
        s
    }

    /// Rejects what [`set_state`](FetchTheKey::set_state) rejects (but an agent on the goal
    /// holding every key, as a finished episode leaves it), and non-integral numbers.
    fn restore(&mut self, state: &[f64]) -> Result<()> {
        let k = self.cfg.keys;
        check_snapshot_len(ID, state, 4 + 2 * k)?;
        let n = (0..state.len()).map(|i| snapshot_count(state, i)).collect::<Result<Vec<usize>>>()?;
        let keys: Vec<(usize, usize)> = n[4..].chunks_exact(2).map(|c| (c[0], c[1])).collect();
        self.check_state((n[0], n[1]), n[2], &keys, true)?;
        self.agent = (n[0], n[1]);
        self.held = n[2];
        self.steps = n[3];
        self.keys[1..=k].copy_from_slice(&keys);
        Ok(())
    }

    fn max_return(&self) -> Option<f32> {
        Some(if self.cfg.scale_rewards { SCALED_MAX_RETURN } else { self.cfg.unscaled_max_return() as f32 })
    }

    /// `#` wall, `D` locked door, `/` open door, `.` free, digit `i` key `i` not yet taken, `G`
    /// goal, `A` agent; one line per row.
    fn render(&self) -> String {
        let mut s = String::with_capacity((self.width + 1) * HEIGHT);
        for y in 0..HEIGHT {
            for x in 0..self.width {
                let ch = if (x, y) == self.agent {
                    'A'
                } else if let Some(i) = (self.held + 1..=self.cfg.keys).find(|&i| self.keys[i] == (x, y)) {
                    char::from_digit(i as u32, 10).unwrap_or('K')
                } else {
                    match self.grid[self.pidx(x, y)] {
                        FREE => '.',
                        WALL => '#',
                        GOAL => 'G',
                        d if usize::from(d - DOOR) <= self.held => '/',
                        _ => 'D',
                    }
                };
                s.push(ch);
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use rand::SeedableRng;

    use super::*;

    fn rng(seed: u64) -> Rng {
        Rng::seed_from_u64(seed)
    }

    fn env(keys: usize, scale: bool) -> FetchTheKey {
        FetchTheKey::new(Config { scale_rewards: scale, ..Config::new(keys) })
    }

    /// Keys in the centre-top of their rooms, out of the agent's corridor at y = 3.
    fn default_keys(k: usize) -> Vec<(usize, usize)> {
        (1..=k).map(|i| (6 * i + 3, 1)).collect()
    }

    fn step(e: &mut FetchTheKey, a: usize) -> Step {
        let mut obs = [0.0; OBS_SIZE];
        e.step(&Action::Discrete(a), &mut rng(0), &mut obs)
    }

    fn params(kv: &[(&str, &str)]) -> BTreeMap<String, String> {
        kv.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    #[test]
    fn map_layout_and_render() {
        let mut e = env(2, true);
        let expected = "\
#########################
#A....#.....#.....#.....#
#.....#..1..#..2..#.....#
#...../.....D.....D..G..#
#.....#.....#.....#.....#
#.....#.....#.....#.....#
#########################
";
        e.set_state((1, 1), 0, &[(9, 2), (15, 2)]).unwrap();
        assert_eq!(e.render(), expected);
        assert_eq!(e.width(), 25);
        assert_eq!(e.height(), 7);
        assert_eq!(e.goal(), (21, 3));
        for k in 1..=MAX_KEYS {
            let e = env(k, true);
            assert_eq!(e.width(), 6 * (k + 2) + 1);
            assert_eq!(e.goal(), (6 * (k + 1) + 3, 3));
            assert_eq!(e.render().lines().count(), 7);
            assert!(e.render().lines().all(|l| l.len() == e.width()));
        }
    }

    #[test]
    fn walls_block() {
        let mut e = env(1, true);
        e.set_state((1, 1), 0, &default_keys(1)).unwrap();
        let s = step(&mut e, UP);
        assert_eq!(e.agent(), (1, 1));
        assert_eq!(s, Step { reward: 0.0, terminated: false, truncated: false });
        step(&mut e, LEFT);
        assert_eq!(e.agent(), (1, 1));
        assert_eq!(e.steps(), 2, "a blocked move still counts");
        // The inner wall next to the door.
        e.set_state((5, 2), 0, &default_keys(1)).unwrap();
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (5, 2));
        e.set_state((5, 5), 0, &default_keys(1)).unwrap();
        step(&mut e, DOWN);
        assert_eq!(e.agent(), (5, 5));
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (5, 5));
        // Moves inside a room do move.
        step(&mut e, UP);
        assert_eq!(e.agent(), (5, 4));
        step(&mut e, LEFT);
        assert_eq!(e.agent(), (4, 4));
    }

    #[test]
    fn start_door_is_always_open() {
        let mut e = env(3, true);
        e.set_state((5, 3), 0, &default_keys(3)).unwrap();
        assert!(e.passable(6, 3));
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (6, 3));
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (7, 3));
        assert!(e.render().lines().nth(3).unwrap().starts_with("#...../"));
    }

    #[test]
    fn locked_door_blocks_and_opens_with_the_key() {
        let mut e = env(2, true);
        // In key room 1 at its right edge, next to door 1 (x = 12), without key 1.
        e.set_state((11, 3), 0, &default_keys(2)).unwrap();
        assert!(!e.passable(12, 3));
        let s = step(&mut e, RIGHT);
        assert_eq!(e.agent(), (11, 3));
        assert_eq!(s.reward, 0.0);
        // Take key 1, which lies just above.
        let mut keys = default_keys(2);
        keys[0] = (11, 2);
        e.set_state((11, 3), 0, &keys).unwrap();
        let s = step(&mut e, UP);
        assert_eq!(e.keys_held(), 1);
        assert!(s.reward > 0.0);
        assert!(e.passable(12, 3));
        step(&mut e, DOWN);
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (12, 3));
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (13, 3));
        // The goal door (door 2) stays locked with one key of two.
        e.set_state((17, 3), 1, &default_keys(2)).unwrap();
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (17, 3));
        e.set_state((17, 3), 2, &default_keys(2)).unwrap();
        step(&mut e, RIGHT);
        assert_eq!(e.agent(), (18, 3));
        // Doors are locked from the other side too.
        let mut e1 = env(1, true);
        e1.set_state((1, 1), 0, &default_keys(1)).unwrap();
        assert_eq!(e1.render().lines().nth(3).unwrap(), "#...../.....D..G..#");
        e1.set_state((1, 1), 1, &default_keys(1)).unwrap();
        assert_eq!(e1.render().lines().nth(3).unwrap(), "#...../...../..G..#");
    }

    #[test]
    fn key_reward_scaled_and_unscaled() {
        for k in 1..=MAX_KEYS {
            for scale in [true, false] {
                let mut e = env(k, scale);
                let mut keys = default_keys(k);
                keys[0] = (8, 3);
                e.set_state((7, 3), 0, &keys).unwrap();
                let s = step(&mut e, RIGHT);
                let expected = if scale { 2.0 * 10.0 / (2.0 * k as f32 + 10.0) } else { 2.0 };
                assert!((s.reward - expected).abs() < 1e-6, "k={k} scale={scale}: {}", s.reward);
                assert!(!s.terminated && !s.truncated);
                assert_eq!(e.keys_held(), 1);
                // The key is gone: leaving and coming back gives nothing.
                assert_eq!(step(&mut e, LEFT).reward, 0.0);
                assert_eq!(step(&mut e, RIGHT).reward, 0.0);
                assert_eq!(e.keys_held(), 1);
                assert_eq!(e.render().chars().filter(|&c| c == '1').count(), 0);
            }
        }
        // A later key is only taken after the earlier ones (it is behind their door anyway).
        let mut e = env(2, false);
        e.set_state((14, 3), 1, &[(9, 1), (15, 3)]).unwrap();
        assert_eq!(step(&mut e, RIGHT).reward, 2.0);
        assert_eq!(e.keys_held(), 2);
    }

    #[test]
    fn goal_terminates_with_its_reward() {
        for k in 1..=MAX_KEYS {
            for scale in [true, false] {
                let mut e = env(k, scale);
                let (gx, gy) = e.goal();
                e.set_state((gx - 1, gy), k, &default_keys(k)).unwrap();
                let s = step(&mut e, RIGHT);
                let expected = if scale { 10.0 * 10.0 / (2.0 * k as f32 + 10.0) } else { 10.0 };
                assert!((s.reward - expected).abs() < 1e-5, "k={k} scale={scale}: {}", s.reward);
                assert!(s.terminated);
                assert!(!s.truncated);
                assert_eq!(e.agent(), e.goal());
                let m = e.max_return().unwrap();
                assert_eq!(m, if scale { 10.0 } else { 2.0 * k as f32 + 10.0 });
            }
        }
        // Termination wins over truncation on the last step.
        let mut e = FetchTheKey::new(Config { max_steps: 1, ..Config::new(1) });
        e.set_state((14, 3), 1, &default_keys(1)).unwrap();
        let s = step(&mut e, RIGHT);
        assert!(s.terminated && !s.truncated);
    }

    #[test]
    fn truncates_at_max_steps() {
        for max_steps in [1, 7, Config::default_max_steps(1)] {
            let mut e = FetchTheKey::new(Config { max_steps, ..Config::new(1) });
            let mut obs = [0.0; OBS_SIZE];
            e.reset(&mut rng(3), &mut obs);
            for i in 1..=max_steps {
                // Bump into the top wall forever.
                let s = step(&mut e, UP);
                assert!(!s.terminated);
                assert_eq!(s.truncated, i == max_steps, "step {i} of {max_steps}");
            }
        }
        assert_eq!(Config::new(1).max_steps, 120);
        assert_eq!(Config::new(3).max_steps, 200);
    }

    #[test]
    fn observation_encoding_at_a_known_position() {
        let mut e = env(2, true);
        // Agent just left of door 1 (x = 12) in key room 1, key 1 at (10, 2) up-left, no key held.
        e.set_state((11, 3), 0, &[(10, 2), (13, 3)]).unwrap();
        let mut obs = [9.0; OBS_SIZE];
        e.observe(&mut obs);
        assert_eq!(obs.len(), 27);
        assert_eq!(obs[0], 11.0 / 32.0);
        assert_eq!(obs[1], 3.0 / 8.0);
        assert_eq!(obs[2], 0.0);
        #[rustfmt::skip]
        let cells = [
            // dy = -2: y = 1, x = 9..=13
            0.0, 0.0, 0.0, 1.0, 0.0,
            // dy = -1: y = 2 (key 1 at x = 10)
            0.0, 0.5, 0.0, 1.0, 0.0,
            // dy = 0: y = 3, the agent skipped; door 1 locked; key 2 at (13, 3) is not the next key
            0.0, 0.0, /* agent */ 0.75, 0.0,
            // dy = 1
            0.0, 0.0, 0.0, 1.0, 0.0,
            // dy = 2
            0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        assert_eq!(&obs[3..], &cells[..]);

        // Holding key 1 the door is open, key 2 is now the next key, key 1 is gone.
        e.set_state((11, 3), 1, &[(10, 2), (13, 3)]).unwrap();
        e.observe(&mut obs);
        assert_eq!(obs[2], 1.0 / 5.0);
        assert_eq!(obs[3 + 6], code::FREE, "key 1 was taken");
        assert_eq!(obs[3 + 12], code::OPEN_DOOR);
        assert_eq!(obs[3 + 13], code::KEY);

        // Near the map corner the outside reads as wall; the start door is open.
        let mut e1 = env(1, true);
        e1.set_state((5, 5), 0, &default_keys(1)).unwrap();
        e1.observe(&mut obs);
        #[rustfmt::skip]
        let corner = [
            // y = 3, x = 3..=7: door 0 at x = 6 is open
            0.0, 0.0, 0.0, 0.25, 0.0,
            // y = 4: the wall between room 0 and room 1
            0.0, 0.0, 0.0, 1.0, 0.0,
            // y = 5
            0.0, 0.0, /* agent */ 1.0, 0.0,
            // y = 6: the outer wall; y = 7: outside the map
            1.0, 1.0, 1.0, 1.0, 1.0,
            1.0, 1.0, 1.0, 1.0, 1.0,
        ];
        assert_eq!(&obs[3..], &corner[..]);

        // The goal shows as -1.
        let mut e2 = env(1, true);
        e2.set_state((15, 1), 1, &default_keys(1)).unwrap();
        e2.observe(&mut obs);
        // Goal (15, 3) is dx = 0, dy = +2: the 23rd cell of the window (index 3 + 21).
        assert_eq!(obs[3 + 21], code::GOAL);
        assert_eq!(obs.iter().filter(|&&v| v == code::GOAL).count(), 1);
        assert_eq!(e.observation_size(), OBS_SIZE);
        assert_eq!(e.action_space(), ActionSpace::Discrete { n: 4 });
    }

    #[test]
    fn reset_ranges_over_many_seeds() {
        for k in 1..=MAX_KEYS {
            let mut e = env(k, true);
            let mut obs = [0.0; OBS_SIZE];
            let mut r = rng(k as u64);
            let mut agent_cells = std::collections::HashSet::new();
            let mut key1_cells = std::collections::HashSet::new();
            for _ in 0..2000 {
                e.reset(&mut r, &mut obs);
                let (x, y) = e.agent();
                assert!((1..=5).contains(&x) && (1..=5).contains(&y), "agent at ({x}, {y})");
                agent_cells.insert((x, y));
                for i in 1..=k {
                    let (kx, ky) = e.key_position(i).unwrap();
                    assert!((6 * i + 1..=6 * i + 5).contains(&kx) && (1..=5).contains(&ky), "key {i} at ({kx}, {ky})");
                }
                key1_cells.insert(e.key_position(1).unwrap());
                assert_eq!(e.keys_held(), 0);
                assert_eq!(e.steps(), 0);
                assert_eq!(e.goal(), (6 * (k + 1) + 3, 3));
                assert_eq!(obs[2], 0.0);
                assert_eq!(obs[0], x as f32 / 32.0);
            }
            assert_eq!(agent_cells.len(), 25, "every start cell occurs");
            assert_eq!(key1_cells.len(), 25, "every key cell occurs");
            assert_eq!(e.key_position(0), None);
            assert_eq!(e.key_position(k + 1), None);
        }
    }

    /// Shortest path (as actions) from the agent to `target` with the current keys.
    fn path_to(e: &FetchTheKey, target: (usize, usize)) -> Vec<usize> {
        let (w, h) = (e.width(), e.height());
        let mut prev = vec![None; w * h];
        let start = e.agent();
        let mut queue = VecDeque::from([start]);
        prev[start.1 * w + start.0] = Some((start, 0));
        while let Some((x, y)) = queue.pop_front() {
            if (x, y) == target {
                break;
            }
            for (a, (nx, ny)) in [(UP, (x, y - 1)), (DOWN, (x, y + 1)), (LEFT, (x - 1, y)), (RIGHT, (x + 1, y))] {
                if e.passable(nx, ny) && prev[ny * w + nx].is_none() {
                    prev[ny * w + nx] = Some(((x, y), a));
                    queue.push_back((nx, ny));
                }
            }
        }
        let mut actions = Vec::new();
        let mut at = target;
        while at != start {
            let (p, a) = prev[at.1 * w + at.0].expect("target reachable");
            actions.push(a);
            at = p;
        }
        actions.reverse();
        actions
    }

    /// Plays one episode with a shortest-path expert; returns (return, steps, terminated).
    fn scripted_episode(e: &mut FetchTheKey, seed: u64) -> (f32, usize, bool) {
        let mut r = rng(seed);
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut r, &mut obs);
        let mut ret = 0.0f32;
        loop {
            let target = e.key_position(e.keys_held() + 1).unwrap_or(e.goal());
            for a in path_to(e, target) {
                let s = e.step(&Action::Discrete(a), &mut r, &mut obs);
                ret += s.reward;
                if s.terminated || s.truncated {
                    return (ret, e.steps(), s.terminated);
                }
            }
        }
    }

    #[test]
    fn scripted_optimal_episode_returns_exactly_ten() {
        for k in 1..=MAX_KEYS {
            for seed in 0..50 {
                let mut e = env(k, true);
                let (ret, steps, terminated) = scripted_episode(&mut e, seed);
                assert!(terminated, "k={k} seed={seed}: the expert reaches the goal");
                assert_eq!(ret, 10.0, "k={k} seed={seed}");
                assert!(steps < e.config().max_steps, "k={k}: {steps} steps");
                let mut e = env(k, false);
                let (ret, _, _) = scripted_episode(&mut e, seed);
                assert_eq!(ret, 2.0 * k as f32 + 10.0);
            }
        }
    }

    #[test]
    fn equal_seeds_give_equal_episodes() {
        let run = |seed: u64| {
            let mut e = env(3, true);
            let mut r = rng(seed);
            let mut obs = [0.0; OBS_SIZE];
            let mut trace = Vec::new();
            e.reset(&mut r, &mut obs);
            trace.extend_from_slice(&obs);
            for _ in 0..500 {
                let a = r.random_range(0..4);
                let s = e.step(&Action::Discrete(a), &mut r, &mut obs);
                trace.extend_from_slice(&obs);
                trace.push(s.reward);
                if s.terminated || s.truncated {
                    e.reset(&mut r, &mut obs);
                    trace.extend_from_slice(&obs);
                }
            }
            (trace, e.render())
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7).0, run(8).0);
    }

    #[test]
    fn params_parse_and_bad_ones_are_rejected() {
        assert_eq!(
            Config::from_params(&BTreeMap::new()).unwrap(),
            Config { keys: 1, max_steps: 120, scale_rewards: true }
        );
        let c = Config::from_params(&params(&[("keys", "3"), ("scale_rewards", "false")])).unwrap();
        assert_eq!(c, Config { keys: 3, max_steps: 200, scale_rewards: false });
        let c = Config::from_params(&params(&[("keys", "2"), ("max_steps", "17")])).unwrap();
        assert_eq!(c.max_steps, 17);
        for (kv, name) in [
            (&[("keys", "0")][..], "keys"),
            (&[("keys", "6")][..], "keys"),
            (&[("keys", "two")][..], "keys"),
            (&[("keys", "-1")][..], "keys"),
            (&[("max_steps", "0")][..], "max_steps"),
            (&[("max_steps", "1.5")][..], "max_steps"),
            (&[("max_steps", "100001")][..], "max_steps"),
            // Refused before the default step limit, 40 (keys + 2), would overflow.
            (&[("keys", "18446744073709551615")][..], "keys"),
            (&[("scale_rewards", "maybe")][..], "scale_rewards"),
            (&[("key", "1")][..], "key"),
        ] {
            match Config::from_params(&params(kv)) {
                Err(err @ Error::InvalidParameter { .. }) => {
                    let Error::InvalidParameter { name: n, .. } = &err else { unreachable!() };
                    assert_eq!(n, name, "{kv:?}");
                    assert!(err.to_string().contains(&format!("`{name}`")), "{err}");
                }
                other => panic!("{kv:?}: expected InvalidParameter, got {other:?}"),
            }
        }
        let e = crate::env::EnvSpec::new(ID).with("keys", 2).make().unwrap();
        assert_eq!(e.observation_size(), OBS_SIZE);
        assert!(crate::env::EnvSpec::new(ID).with("keys", 9).make().is_err());
    }

    #[test]
    fn set_state_rejects_impossible_states() {
        let mut e = env(2, true);
        let keys = default_keys(2);
        assert!(e.set_state((0, 0), 0, &keys).is_err(), "wall");
        assert!(e.set_state((13, 3), 0, &keys).is_err(), "behind a locked door");
        assert!(e.set_state((12, 3), 0, &keys).is_err(), "on a locked door");
        assert!(e.set_state((12, 3), 1, &keys).is_ok(), "on an open door");
        assert!(e.set_state((9, 1), 0, &keys).is_err(), "on the next key");
        assert!(e.set_state((21, 3), 2, &keys).is_err(), "on the goal");
        assert!(e.set_state((1, 1), 3, &keys).is_err(), "too many keys");
        assert!(e.set_state((1, 1), 0, &keys[..1]).is_err(), "too few key positions");
        assert!(e.set_state((1, 1), 0, &[(3, 3), (15, 1)]).is_err(), "key 1 outside room 1");
        assert!(matches!(e.set_state((0, 0), 0, &keys), Err(Error::InvalidInput { .. })));
    }

    /// Random actions from `r` for `n` steps, resetting after every episode (see
    /// [`crate::env::random_walk`]).
    fn random_walk(e: &mut FetchTheKey, r: &mut Rng, obs: &mut [f32; OBS_SIZE], n: usize) -> Vec<f32> {
        crate::env::random_walk(e, r, obs, n, |r| Action::Discrete(r.random_range(0..4)))
    }

    #[test]
    fn snapshot_restore_continues_exactly() {
        for k in [1, 3, MAX_KEYS] {
            for warmup in [0, 1, 37, 450] {
                let mut e = env(k, true);
                let mut r = rng(40 + k as u64);
                let mut obs = [0.0; OBS_SIZE];
                e.reset(&mut r, &mut obs);
                random_walk(&mut e, &mut r, &mut obs, warmup);
                let snap = e.snapshot();
                assert_eq!(snap.len(), 4 + 2 * k);
                // A fresh environment given the snapshot is the same environment.
                let mut fresh = env(k, true);
                fresh.restore(&snap).unwrap();
                assert_eq!(fresh.snapshot(), snap);
                assert_eq!((fresh.agent(), fresh.keys_held(), fresh.steps()), (e.agent(), e.keys_held(), e.steps()));
                let mut seen = [0.0; OBS_SIZE];
                fresh.observe(&mut seen);
                assert_eq!(seen, obs, "k={k} warmup={warmup}");
                let (mut r1, mut r2) = (r.clone(), r.clone());
                let mut obs2 = obs;
                let a = random_walk(&mut e.clone(), &mut r1, &mut obs, 400);
                let b = random_walk(&mut fresh, &mut r2, &mut obs2, 400);
                assert_eq!(a, b, "k={k} warmup={warmup}");
            }
        }
        // A finished episode (agent on the goal) restores too.
        let mut e = env(1, true);
        let (gx, gy) = e.goal();
        e.set_state((gx - 1, gy), 1, &default_keys(1)).unwrap();
        assert!(step(&mut e, RIGHT).terminated);
        let mut fresh = env(1, true);
        fresh.restore(&e.snapshot()).unwrap();
        assert_eq!(fresh.agent(), e.goal());
    }

    #[test]
    fn restore_rejects_bad_states() {
        let mut e = env(2, true);
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(1), &mut obs);
        let good = e.snapshot();
        let mut bad_states = vec![vec![], good[..good.len() - 1].to_vec(), [&good[..], &[1.0]].concat()];
        for (i, v) in [(0, 1.5), (1, -1.0), (2, f64::NAN), (3, f64::INFINITY), (4, 0.5)] {
            let mut s = good.clone();
            s[i] = v;
            bad_states.push(s);
        }
        // A wall, behind a locked door, too many keys, key 1 outside room 1, on the next key.
        let with = |agent: (f64, f64), held: f64, keys: [f64; 4]| {
            vec![agent.0, agent.1, held, 3.0, keys[0], keys[1], keys[2], keys[3]]
        };
        bad_states.push(with((0.0, 0.0), 0.0, [9.0, 1.0, 15.0, 1.0]));
        bad_states.push(with((13.0, 3.0), 0.0, [9.0, 1.0, 15.0, 1.0]));
        bad_states.push(with((1.0, 1.0), 3.0, [9.0, 1.0, 15.0, 1.0]));
        bad_states.push(with((1.0, 1.0), 0.0, [3.0, 1.0, 15.0, 1.0]));
        bad_states.push(with((9.0, 1.0), 0.0, [9.0, 1.0, 15.0, 1.0]));
        bad_states.push(with((21.0, 3.0), 1.0, [9.0, 1.0, 15.0, 1.0]));
        for s in &bad_states {
            assert!(matches!(e.restore(s), Err(Error::InvalidInput { .. })), "{s:?} was accepted");
            assert_eq!(e.snapshot(), good, "a rejected state leaves the environment as it was");
        }
        e.restore(&with((1.0, 1.0), 0.0, [9.0, 1.0, 15.0, 1.0])).unwrap();
        assert_eq!((e.agent(), e.steps()), ((1, 1), 3));
        // A snapshot of a fresh environment (never reset) is a valid state.
        env(2, true).restore(&env(2, true).snapshot()).unwrap();
    }

    #[test]
    fn a_wrong_action_is_an_idle_move() {
        let mut e = FetchTheKey::new(Config { max_steps: 3, ..Config::new(1) });
        let mut obs = [0.0; OBS_SIZE];
        e.reset(&mut rng(0), &mut obs);
        let (before, agent) = (obs, e.agent());
        let wrong = [Action::Discrete(4), Action::Discrete(usize::MAX), Action::Continuous(vec![0.5])];
        for (i, a) in wrong.iter().enumerate() {
            let err = e.check_action(a).unwrap_err();
            assert!(matches!(err, Error::InvalidInput { ref field, .. } if field == "action"), "{err}");
            let s = e.step(a, &mut rng(0), &mut obs);
            assert_eq!((s.reward, s.terminated, s.truncated), (0.0, false, i == 2), "{a:?}");
            assert_eq!(e.agent(), agent);
            assert_eq!(e.steps(), i + 1, "an idle move counts as a step");
            assert_eq!(obs, before, "{a:?} changed what the agent sees");
        }
        e.check_action(&Action::Discrete(3)).unwrap();
    }
}
