//! Where FetchTheKey's rooms and doors are: `layout=row` (every room in one row) and
//! `layout=grid` (the paper's Figure 3: rooms on a 2-D grid, the start room up-left).
//!
//! Both layouts number the rooms along the path the agent must take: room 0 is the start room,
//! rooms 1..=k the key rooms (key `i` lies in room `i`), room k + 1 the goal room. Every room is
//! 5x5 free cells; rooms are 6 cells apart, so one wall cell separates two neighbours. Door `r`
//! is the single cell in the middle of the wall between room `r` and room `r + 1`; rooms that
//! are neighbours on the map but not along the path share a plain wall.
//!
//! The `grid` maps for 1..=5 keys after a reset with seed 0 (`prrd env render fetch-the-key --keys K
//! --param layout=grid`; `A` agent, digit `i` key `i`, `G` goal, `/` open door, `D` locked door):
//!
//! keys=1:
//! ```text
//! #############
//! #.....#.....#
//! #.....#.....#
//! #...../.....#
//! #.A...#..1..#
//! #.....#.....#
//! #########D###
//! #######.....#
//! #######.....#
//! #######..G..#
//! #######.....#
//! #######.....#
//! #############
//! ```
//! keys=2:
//! ```text
//! #############
//! #.....#.....#
//! #.....#.....#
//! #...../.....#
//! #.A...#..1..#
//! #.....#.....#
//! #########D###
//! #.....#.....#
//! #.....#.....#
//! #..G..D.....#
//! #.....#...2.#
//! #.....#.....#
//! #############
//! ```
//! keys=3:
//! ```text
//! #############
//! #.....#.....#
//! #.....#.....#
//! #...../.....#
//! #.A...#..1..#
//! #.....#.....#
//! #########D###
//! #.....#.....#
//! #.....#.....#
//! #.3...D.....#
//! #.....#...2.#
//! #.....#.....#
//! ###D#########
//! #.....#######
//! #.....#######
//! #..G..#######
//! #.....#######
//! #.....#######
//! #############
//! ```
//! keys=4:
//! ```text
//! #############
//! #.....#.....#
//! #.....#.....#
//! #...../.....#
//! #.A...#..1..#
//! #.....#.....#
//! #########D###
//! #.....#.....#
//! #.....#.....#
//! #.3...D.....#
//! #.....#...2.#
//! #.....#.....#
//! ###D#########
//! #.....#.....#
//! #.....#.....#
//! #..4..D..G..#
//! #.....#.....#
//! #.....#.....#
//! #############
//! ```
//! keys=5:
//! ```text
//! #############
//! #.....#.....#
//! #.....#.....#
//! #...../.....#
//! #.A...#..1..#
//! #.....#.....#
//! #########D###
//! #.....#.....#
//! #.....#.....#
//! #.3...D.....#
//! #.....#...2.#
//! #.....#.....#
//! ###D#########
//! #.....#.....#
//! #.....#.....#
//! #..4..D.....#
//! #.....#..5..#
//! #.....#.....#
//! #########D###
//! #######.....#
//! #######.....#
//! #######..G..#
//! #######.....#
//! #######.....#
//! #############
//! ```
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The side of a room in cells.
pub const ROOM: usize = 5;
/// Columns of rooms in the grid layout.
pub const GRID_COLUMNS: usize = 2;

/// How the rooms are placed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// The `k + 2` rooms left to right in one row (the layout of `models/fetch-the-key/1`).
    #[default]
    Row,
    /// The rooms on a grid of [`GRID_COLUMNS`] columns, snaking down: row 0 left to right, row
    /// 1 right to left, and so on. The start room is up-left and the path turns in every key
    /// room (it enters from one side and leaves through a perpendicular wall).
    Grid,
}

impl Layout {
    /// Every layout, as named in the `layout` parameter.
    pub const ALL: [Layout; 2] = [Layout::Row, Layout::Grid];

    /// The name in the `layout` parameter.
    pub fn name(self) -> &'static str {
        match self {
            Layout::Row => "row",
            Layout::Grid => "grid",
        }
    }

    /// From the `layout` parameter's value.
    pub fn parse(s: &str) -> Result<Self> {
        Layout::ALL
            .into_iter()
            .find(|l| l.name() == s)
            .ok_or_else(|| Error::param("layout", format!("must be `row` or `grid`, got `{s}`")))
    }

    /// The divisors of the agent's x and y in the observation: constants per layout, not the
    /// map's size, so that a position means the same thing whatever the number of keys.
    pub fn position_scale(self) -> (f32, f32) {
        match self {
            Layout::Row => (32.0, 8.0),
            Layout::Grid => (16.0, 32.0),
        }
    }

    /// The (column, row) of room `r` on the layout's grid of rooms.
    fn slot(self, r: usize) -> (usize, usize) {
        match self {
            Layout::Row => (r, 0),
            Layout::Grid => {
                let row = r / GRID_COLUMNS;
                let i = r % GRID_COLUMNS;
                (if row.is_multiple_of(2) { i } else { GRID_COLUMNS - 1 - i }, row)
            }
        }
    }
}

/// The static geometry of one map.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Map width in cells (outer wall included).
    pub width: usize,
    /// Map height in cells (outer wall included).
    pub height: usize,
    /// The top-left free cell of room `r`, for `r` in `0..=keys + 1`.
    pub rooms: Vec<(usize, usize)>,
    /// Door `r`, between room `r` and room `r + 1`, for `r` in `0..=keys`.
    pub doors: Vec<(usize, usize)>,
}

impl Geometry {
    /// The geometry of `layout` with `keys` keys (`keys + 2` rooms).
    pub fn new(layout: Layout, keys: usize) -> Self {
        let n = keys + 2;
        let slots: Vec<(usize, usize)> = (0..n).map(|r| layout.slot(r)).collect();
        let columns = slots.iter().map(|s| s.0).max().unwrap_or(0) + 1;
        let rows = slots.iter().map(|s| s.1).max().unwrap_or(0) + 1;
        let rooms = slots.iter().map(|&(c, r)| (6 * c + 1, 6 * r + 1)).collect();
        let doors = slots
            .windows(2)
            .map(|w| {
                let ((c0, r0), (c1, r1)) = (w[0], w[1]);
                if r0 == r1 { (6 * c0.max(c1), 6 * r0 + 3) } else { (6 * c0 + 3, 6 * r0.max(r1)) }
            })
            .collect();
        Geometry { width: 6 * columns + 1, height: 6 * rows + 1, rooms, doors }
    }

    /// The room whose free cells hold `(x, y)`, if any.
    pub fn room_of(&self, (x, y): (usize, usize)) -> Option<usize> {
        self.rooms.iter().position(|&(x0, y0)| (x0..x0 + ROOM).contains(&x) && (y0..y0 + ROOM).contains(&y))
    }

    /// Cell `i` (0..25, row by row) of room `r`.
    pub fn cell(&self, r: usize, i: usize) -> (usize, usize) {
        let (x0, y0) = self.rooms[r];
        (x0 + i % ROOM, y0 + i / ROOM)
    }

    /// The centre of room `r`.
    pub fn centre(&self, r: usize) -> (usize, usize) {
        self.cell(r, ROOM * ROOM / 2)
    }
}
