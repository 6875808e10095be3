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
            let mut e = grid_env(k);
            let (ret, steps, terminated) = scripted_episode(&mut e, seed);
            assert!(terminated && ret == 10.0, "grid k={k} seed={seed}: the expert returns {ret}");
            assert!(steps < e.config().max_steps, "grid k={k}: {steps} steps");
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
        Config { keys: 1, layout: Layout::Row, max_steps: 120, scale_rewards: true }
    );
    let c = Config::from_params(&params(&[("keys", "3"), ("scale_rewards", "false")])).unwrap();
    assert_eq!(c, Config { keys: 3, layout: Layout::Row, max_steps: 200, scale_rewards: false });
    let c = Config::from_params(&params(&[("keys", "2"), ("layout", "grid")])).unwrap();
    assert_eq!(c, Config::new(2).with_layout(Layout::Grid));
    assert_eq!(Config::from_params(&params(&[("layout", "row")])).unwrap().layout, Layout::Row);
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
        (&[("layout", "diagonal")][..], "layout"),
        (&[("layout", "Grid")][..], "layout"),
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

/// Random actions from `r` for `n` steps, resetting after every episode; the rewards and
/// observations along the way.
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

fn grid_env(keys: usize) -> FetchTheKey {
    FetchTheKey::new(Config::new(keys).with_layout(Layout::Grid))
}

/// The maps of the grid layout for 1..=5 keys, as `prrd env render fetch-the-key --keys K
/// --param layout=grid --seed 0` prints them after a reset (the same in the README).
const GRID_MAPS: [&str; 5] = [
    "\
#############
#.....#.....#
#.....#.....#
#...../.....#
#.A...#..1..#
#.....#.....#
#########D###
#######.....#
#######.....#
#######..G..#
#######.....#
#######.....#
#############
",
    "\
#############
#.....#.....#
#.....#.....#
#...../.....#
#.A...#..1..#
#.....#.....#
#########D###
#.....#.....#
#.....#.....#
#..G..D.....#
#.....#...2.#
#.....#.....#
#############
",
    "\
#############
#.....#.....#
#.....#.....#
#...../.....#
#.A...#..1..#
#.....#.....#
#########D###
#.....#.....#
#.....#.....#
#.3...D.....#
#.....#...2.#
#.....#.....#
###D#########
#.....#######
#.....#######
#..G..#######
#.....#######
#.....#######
#############
",
    "\
#############
#.....#.....#
#.....#.....#
#...../.....#
#.A...#..1..#
#.....#.....#
#########D###
#.....#.....#
#.....#.....#
#.3...D.....#
#.....#...2.#
#.....#.....#
###D#########
#.....#.....#
#.....#.....#
#..4..D..G..#
#.....#.....#
#.....#.....#
#############
",
    "\
#############
#.....#.....#
#.....#.....#
#...../.....#
#.A...#..1..#
#.....#.....#
#########D###
#.....#.....#
#.....#.....#
#.3...D.....#
#.....#...2.#
#.....#.....#
###D#########
#.....#.....#
#.....#.....#
#..4..D.....#
#.....#..5..#
#.....#.....#
#########D###
#######.....#
#######.....#
#######..G..#
#######.....#
#######.....#
#############
",
];

#[test]
fn grid_layout_geometry() {
    for k in 1..=MAX_KEYS {
        let e = grid_env(k);
        let g = e.geometry();
        let rows = (k + 2).div_ceil(GRID_COLUMNS);
        assert_eq!((e.width(), e.height()), (13, 6 * rows + 1), "k={k}");
        assert_eq!(g.rooms.len(), k + 2);
        assert_eq!(g.doors.len(), k + 1);
        assert_eq!(g.rooms[0], (1, 1), "the start room is up-left");
        assert_eq!(e.goal(), (g.rooms[k + 1].0 + 2, g.rooms[k + 1].1 + 2), "the goal is the centre of its room");
        // Consecutive rooms are neighbours, with their door in the middle of the wall between.
        for r in 0..=k {
            let ((x0, y0), (x1, y1)) = (g.rooms[r], g.rooms[r + 1]);
            let (dx, dy) = (x0.abs_diff(x1), y0.abs_diff(y1));
            assert!((dx, dy) == (6, 0) || (dx, dy) == (0, 6), "k={k}: rooms {r} and {}", r + 1);
            let door = g.doors[r];
            let expected = if dy == 0 { (x0.max(x1) - 1, y0 + 2) } else { (x0 + 2, y0.max(y1) - 1) };
            assert_eq!(door, expected);
        }
        // Not a straight corridor: in every key room the path turns.
        for r in 1..=k {
            let (a, b, c) = (g.rooms[r - 1], g.rooms[r], g.rooms[r + 1]);
            let straight = (a.0 == b.0 && b.0 == c.0) || (a.1 == b.1 && b.1 == c.1);
            assert!(!straight, "k={k}: the path goes straight through room {r}");
        }
        // Every free cell is in exactly one room.
        for y in 0..e.height() {
            for x in 0..e.width() {
                let rooms = g.rooms.iter().filter(|&&(x0, y0)| (x0..x0 + 5).contains(&x) && (y0..y0 + 5).contains(&y));
                assert!(rooms.count() <= 1);
            }
        }
    }
}

#[test]
fn grid_maps_render_as_documented() {
    let mut obs = [0.0; OBS_SIZE];
    for (k, expected) in (1..=MAX_KEYS).zip(GRID_MAPS) {
        let mut e = grid_env(k);
        e.reset(&mut rng(0), &mut obs);
        let map = e.render();
        assert_eq!(map, expected, "k={k}:\n{map}");
        assert_eq!(map.matches('G').count(), 1);
        assert_eq!(map.matches('A').count(), 1);
        assert_eq!(map.matches('/').count(), 1, "only door 0 is open at the start");
        assert_eq!(map.matches('D').count(), k, "k={k}:\n{map}");
    }
}

#[test]
fn grid_resets_use_the_rooms_and_the_grid_position_scale() {
    for k in [1, 3, MAX_KEYS] {
        let mut e = grid_env(k);
        let mut obs = [0.0; OBS_SIZE];
        let mut r = rng(11);
        let mut agent_cells = std::collections::HashSet::new();
        for _ in 0..1000 {
            e.reset(&mut r, &mut obs);
            assert_eq!(e.geometry().room_of(e.agent()), Some(0));
            agent_cells.insert(e.agent());
            for i in 1..=k {
                assert_eq!(e.geometry().room_of(e.key_position(i).unwrap()), Some(i), "key {i}");
            }
            let (x, y) = e.agent();
            assert_eq!((obs[0], obs[1]), (x as f32 / 16.0, y as f32 / 32.0));
        }
        assert_eq!(agent_cells.len(), 25);
    }
}

#[test]
fn grid_doors_lock_and_states_are_checked_by_room() {
    // Key 1 in room 1 (up-right), door 1 below it at (9, 6) into room 2.
    let mut e = grid_env(2);
    let keys = [(7, 1), (7, 7)];
    e.set_state((9, 5), 0, &keys).unwrap();
    assert!(!e.passable(9, 6));
    step(&mut e, DOWN);
    assert_eq!(e.agent(), (9, 5), "door 1 is locked without key 1");
    e.set_state((9, 5), 1, &keys).unwrap();
    step(&mut e, DOWN);
    step(&mut e, DOWN);
    assert_eq!(e.agent(), (9, 7));
    // Rooms 0 and 3 (the goal room) are neighbours on the map but share a plain wall.
    assert!(!e.passable(3, 6));
    assert_eq!(e.geometry().doors, [(6, 3), (9, 6), (6, 9)]);
    assert!(e.set_state((9, 7), 0, &keys).is_err(), "room 2 is behind door 1");
    assert!(e.set_state((3, 3), 0, &[(3, 1), (7, 7)]).is_err(), "key 1 outside room 1");
    assert!(e.set_state((3, 3), 0, &[(7, 1), (3, 9)]).is_err(), "key 2 outside room 2");
    let snap = {
        e.set_state((3, 3), 0, &keys).unwrap();
        e.snapshot()
    };
    let mut fresh = grid_env(2);
    fresh.restore(&snap).unwrap();
    assert_eq!(fresh.snapshot(), snap);
}

#[test]
fn grid_scripted_optimal_episode_returns_exactly_ten() {
    for k in 1..=MAX_KEYS {
        for seed in 0..30 {
            let mut e = grid_env(k);
            let (ret, steps, terminated) = scripted_episode(&mut e, seed);
            assert!(terminated, "k={k} seed={seed}: the expert reaches the goal");
            assert_eq!(ret, 10.0, "k={k} seed={seed}");
            assert!(steps < e.config().max_steps, "k={k}: {steps} steps");
        }
    }
}
