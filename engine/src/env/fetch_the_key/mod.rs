//! FetchTheKey, the grid world of the paper's section 4.1.
//!
//! # Layout
//!
//! `k` keys (1 to 5) make `k + 2` rooms of 5x5 free cells: the start room (room 0), the key
//! rooms 1..=k and the goal room (room k+1). Rooms are separated by 1-cell walls and surrounded
//! by an outer wall. Between room `r` and room `r + 1` the wall has a single door cell in its
//! middle ("door `r`"). Door `r` lets the agent through iff it holds at least `r` keys: door 0
//! (start room to key room 1) is always open, the door into key room `i + 1` opens with key
//! `i`, the door into the goal room with all `k` keys. Key `i` lies in room `i`, so keys are
//! necessarily picked up in order. The parameter `layout` places the rooms ([`Layout`]):
//!
//! - `row` (the default, the layout of `models/fetch-the-key/1`): all rooms in one row, left to
//!   right; the map is `6 (k + 2) + 1` cells wide and 7 high; room `r` spans x in
//!   `6r+1..=6r+5`, y in `1..=5`, door `r` is at (`6r + 6`, 3).
//! - `grid` (the paper's Figure 3, the default of `prrd experiment fetch-the-key`): rooms on a
//!   grid of two columns snaking down, the start room up-left: room 0 up-left, room 1 to its
//!   right, room 2 below room 1, room 3 left of room 2, room 4 below room 3, and so on. The map
//!   is 13 wide and `6 ceil((k + 2) / 2) + 1` high; the path turns in every key room. The
//!   maps for 1..=5 keys are drawn in `layout.rs` and the README.
//!
//! On reset the agent stands on a uniformly random cell of the start room, key `i` on a uniformly
//! random cell of key room `i`, and the goal is always the centre of the goal room.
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
//! | 0 | agent x / 32 (`row`) or / 16 (`grid`) ([`Layout::position_scale`]) |
//! | 1 | agent y / 8 (`row`) or / 32 (`grid`) |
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

mod layout;
pub use layout::{GRID_COLUMNS, Geometry, Layout, ROOM};

/// The environment id.
pub const ID: &str = "fetch-the-key";

/// Length of the observation.
pub const OBS_SIZE: usize = 27;
/// The largest number of keys.
pub const MAX_KEYS: usize = 5;
/// The divisor of the agent's x in the observation with `layout=row` (a constant, not the map width).
pub const POS_SCALE_X: f32 = 32.0;
/// The divisor of the agent's y in the observation with `layout=row` (a constant, not the map height).
pub const POS_SCALE_Y: f32 = 8.0;
/// The unscaled reward for picking up a key.
pub const KEY_REWARD: f32 = 2.0;
/// The unscaled reward for reaching the goal.
pub const GOAL_REWARD: f32 = 10.0;
/// The best return of an episode with `scale_rewards`.
pub const SCALED_MAX_RETURN: f32 = 10.0;
/// The map height with `layout=row` (every key count).
pub const HEIGHT: usize = 7;
/// The y of every door and of the goal with `layout=row`.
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

/// Width of the `layout=row` map for `keys` keys: `6 (keys + 2) + 1`.
pub fn map_width(keys: usize) -> usize {
    6 * (keys + 2) + 1
}

/// Parameters (`keys`, `layout`, `max_steps`, `scale_rewards`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Config {
    /// Number of keys, 1..=5 (default 1); the map has `keys + 2` rooms.
    pub keys: usize,
    /// Where the rooms are: `row` (default) or `grid`.
    pub layout: Layout,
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
    pub const PARAMS: &'static [&'static str] = &["keys", "layout", "max_steps", "scale_rewards"];

    /// `keys` keys in the `row` layout with the default step limit and scaled rewards.
    pub fn new(keys: usize) -> Self {
        Config { keys, layout: Layout::Row, max_steps: Self::default_max_steps(keys), scale_rewards: true }
    }

    /// The same in another layout.
    pub fn with_layout(self, layout: Layout) -> Self {
        Config { layout, ..self }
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
        let layout = p.get("layout").map_or(Ok(Layout::Row), |s| Layout::parse(s))?;
        let cfg = Config { keys, layout, max_steps, scale_rewards };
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
    geometry: Geometry,
    width: usize,
    height: usize,
    /// The divisors of x and y in the observation.
    pos_scale: (f32, f32),
    /// Padded width: `width + 2 PAD`.
    pw: usize,
    /// The static map, `(height + 2 PAD) * pw` cells, row-major, with `PAD` rings of wall.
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
        let geometry = Geometry::new(cfg.layout, k);
        let (width, height) = (geometry.width, geometry.height);
        let pw = width + 2 * PAD;
        let ph = height + 2 * PAD;
        let mut grid = vec![WALL; pw * ph];
        for r in 0..k + 2 {
            for i in 0..ROOM * ROOM {
                let (x, y) = geometry.cell(r, i);
                grid[(y + PAD) * pw + x + PAD] = FREE;
            }
        }
        for (r, &(x, y)) in geometry.doors.iter().enumerate() {
            grid[(y + PAD) * pw + x + PAD] = DOOR + r as u8;
        }
        let goal = geometry.centre(k + 1);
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
            *key = geometry.centre(i);
        }
        let agent = geometry.centre(0);
        FetchTheKey {
            pos_scale: cfg.layout.position_scale(),
            cfg,
            geometry,
            width,
            height,
            pw,
            grid,
            window,
            goal,
            key_reward,
            goal_reward,
            agent,
            keys,
            held: 0,
            steps: 0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }
    /// The map width (`6 (keys + 2) + 1` with `layout=row`).
    pub fn width(&self) -> usize {
        self.width
    }
    /// The map height (7 with `layout=row`).
    pub fn height(&self) -> usize {
        self.height
    }
    /// Where the rooms and doors are.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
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
        x < self.width && y < self.height && self.cell_passable(self.grid[self.pidx(x, y)])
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
            if self.geometry.room_of((x, y)) != Some(room) {
                return bad("keys", format!("key {room} at ({x}, {y}) is not in room {room}"));
            }
        }
        let (x, y) = agent;
        if x >= self.width || y >= self.height || self.grid[self.pidx(x, y)] == WALL {
            return bad("agent", format!("({x}, {y}) is not a free cell"));
        }
        let reachable = match self.grid[self.pidx(x, y)] {
            FREE | GOAL => self.geometry.room_of(agent).is_some_and(|room| room <= keys_held + 1),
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
        obs[0] = x as f32 / self.pos_scale.0;
        obs[1] = y as f32 / self.pos_scale.1;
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
        let a: usize = rng.random_range(0..ROOM * ROOM);
        self.agent = self.geometry.cell(0, a);
        for i in 1..=self.cfg.keys {
            let c: usize = rng.random_range(0..ROOM * ROOM);
            self.keys[i] = self.geometry.cell(i, c);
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
        let mut s = String::with_capacity((self.width + 1) * self.height);
        for y in 0..self.height {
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
mod tests;
