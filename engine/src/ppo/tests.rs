//! The PPO tests: learning, budgets, checkpoints and their encoding.
use std::sync::atomic::{AtomicBool, Ordering};

use rand::SeedableRng;
use sha2::{Digest, Sha256};

use super::checkpoint::CHECKPOINT_MAGIC;
use super::packed;
use super::*;
use crate::bench::{cartpole_task, cleanrl_cartpole};
use crate::mlp::Activation;
use crate::space::Action;
use crate::stack::Stack;

#[test]
fn ppo_learns_cartpole_within_a_small_budget() {
    let mut episodes = Vec::new();
    let mut keep = |finished: &[Episode]| episodes.extend_from_slice(finished);
    let hooks = Hooks { episodes: Some(&mut keep), ..Hooks::default() };
    let (_, o) =
        crate::algo::ppo_scratch(&cartpole_task(), Budget::Steps(80_000), 1, &cleanrl_cartpole(), hooks).unwrap();
    let last = recent_mean(&episodes, 50);
    assert!(last >= 195.0, "mean return of the last 50 episodes: {last}");
    // Returns climbed from the random policy's ~20.
    assert!(recent_mean(&episodes[..20], 20) < 60.0);
    // The outcome keeps the count, the last 100 and the curve of the same episodes.
    assert_eq!(o.episodes.count(), episodes.len() as u64);
    assert_eq!(o.episodes.recent_return(), recent_mean(&episodes, 100));
    assert!(o.episodes.recent().iter().eq(&episodes[episodes.len() - 100..]));
}

#[test]
fn progress_is_reported_and_budget_is_exact() {
    let mut seen = Vec::new();
    let mut cb = |p: &Progress| seen.push(p.clone());
    let cfg = PpoConfig { num_envs: 2, num_steps: 64, hidden: vec![8], ..PpoConfig::default() };
    let hooks = Hooks { progress: Some(&mut cb), ..Hooks::default() };
    let (_, o) = crate::algo::ppo_scratch(&cartpole_task(), Budget::Episodes(30), 3, &cfg, hooks).unwrap();
    assert_eq!(o.episodes.count(), 30);
    assert!(!seen.is_empty());
    assert!(seen.windows(2).all(|w| w[0].episodes <= w[1].episodes && w[0].steps < w[1].steps));
    assert!(seen.iter().all(|p| p.weights == vec![1.0] && p.fraction <= 1.0));
}

impl Checkpoint {
    /// Equal but for the training time.
    pub(super) fn same_state(&self, other: &Checkpoint) -> bool {
        *self == Checkpoint { elapsed: self.elapsed, ..other.clone() }
    }
}

pub(super) fn key_task(k: usize) -> TaskEnv {
    TaskEnv { name: format!("key{k}"), env: crate::env::EnvSpec::new("fetch-the-key").with("keys", k) }
}

pub(super) fn tiny() -> PpoConfig {
    PpoConfig { num_envs: 4, num_steps: 32, epochs: 2, minibatches: 2, hidden: vec![16], ..PpoConfig::default() }
}

/// Algorithm 3's shape: a frozen module, a new trainable residual (weight 0), `w` learned;
/// two tasks, so that slots switch tasks and environments.
pub(super) fn residual_setup(cfg: &PpoConfig, budget: Budget) -> Setup {
    let mut rng = Rng::seed_from_u64(5);
    let frozen = Mlp::orthogonal(&[27, 16, 4], 1.0, Activation::Tanh, &mut rng);
    let trainable = Mlp::orthogonal(&[27, 16, 4], 0.01, Activation::Tanh, &mut rng);
    Setup {
        frozen: vec![frozen],
        trainable: Some(trainable),
        weights: vec![1.0, 0.0],
        train_weights: true,
        log_std: None,
        tasks: vec![key_task(1), key_task(2)],
        budget,
        seed: 11,
        config: cfg.clone(),
    }
}

/// PPO from scratch on CartPole with a step budget that ends mid-rollout.
fn cartpole_setup() -> Setup {
    crate::algo::module_setup(&Stack::empty(), &[cartpole_task()], Budget::Steps(3000), 3, &tiny()).unwrap().1
}

/// PPO from scratch on Pendulum (Gaussian actions, observations normalised and rewards scaled
/// by default), with a step budget that ends mid-rollout.
fn pendulum_setup() -> Setup {
    let task = crate::bench::pendulum_task();
    crate::algo::module_setup(&Stack::empty(), &[task], Budget::Steps(3000), 3, &tiny()).unwrap().1
}

/// Every number of an MLP as bits: its layers, then its input normalisation if it has one.
fn mlp_bits(m: &Mlp) -> Vec<u32> {
    let norm = m.input_norm.iter().flat_map(|n| n.mean.iter().chain(&n.std).chain([&n.clip]));
    m.layers.iter().flat_map(|l| l.weight.iter().chain(&l.bias)).chain(norm).map(|x| x.to_bits()).collect()
}

/// Every number of an outcome, floats as bits (the record and the curve in their packed form).
pub(super) type OutcomeBits = (Option<Vec<u32>>, Vec<u32>, Option<Vec<u32>>, String, String, u64, Vec<u32>);

pub(super) fn outcome_bits(o: &Outcome) -> OutcomeBits {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    (
        o.trainable.as_ref().map(mlp_bits),
        bits(&o.weights),
        o.log_std.as_deref().map(bits),
        serde_json::to_string(&o.episodes).unwrap(),
        serde_json::to_string(&o.weight_curve).unwrap(),
        o.steps,
        mlp_bits(&o.critic),
    )
}

/// Runs `setup` (resuming `resume` if given) until its `k`-th checkpoint (1-based), cancels
/// it there and returns that checkpoint's bytes.
fn interrupt_at(setup: &Setup, resume: Option<Checkpoint>, k: usize) -> Vec<u8> {
    let flag = AtomicBool::new(false);
    let mut taken = Vec::new();
    let mut cb = |c: &Checkpoint| {
        taken.push(c.to_bytes());
        if taken.len() == k {
            flag.store(true, Ordering::Relaxed);
        }
    };
    let hooks = Hooks { cancel: Some(&flag), checkpoint: Some(&mut cb), resume, ..Hooks::default() };
    assert!(matches!(train(setup.clone(), hooks), Err(Error::Cancelled)));
    assert_eq!(taken.len(), k);
    taken.pop().unwrap()
}

#[test]
fn resume_from_a_checkpoint_is_exact() {
    for setup in [residual_setup(&tiny(), Budget::Episodes(60)), cartpole_setup(), pendulum_setup()] {
        let a = outcome_bits(&train(setup.clone(), Hooks::default()).unwrap());
        // Taking checkpoints does not disturb the run; they come after every update but the last.
        let mut all = Vec::new();
        let mut cb = |c: &Checkpoint| all.push(c.clone());
        let hooks = Hooks { checkpoint: Some(&mut cb), ..Hooks::default() };
        let o = train(setup.clone(), hooks).unwrap();
        assert_eq!(outcome_bits(&o), a);
        assert!(all.len() >= 10, "{} checkpoints", all.len());
        // (The last update has none unless the budget then ran out mid-rollout.)
        let updates = o.weight_curve.samples() as usize;
        assert!(all.len() + 1 >= updates && all.len() <= updates);
        assert!(all.windows(2).all(|w| w[0].steps() < w[1].steps() && w[0].episodes() <= w[1].episodes()));
        assert!(all.last().unwrap().steps() < o.steps);
        assert!(all.windows(2).all(|w| w[0].elapsed() <= w[1].elapsed()));
        // Interrupted at the 3rd checkpoint, resumed, interrupted again 5 updates later,
        // resumed again: the same outcome, bit for bit.
        let first = Checkpoint::from_bytes(&interrupt_at(&setup, None, 3)).unwrap();
        assert!(first.same_state(&all[2]));
        let second = Checkpoint::from_bytes(&interrupt_at(&setup, Some(first), 5)).unwrap();
        assert!(second.same_state(&all[7]), "checkpoints of a resumed run are those of the uninterrupted one");
        let mut reported = Vec::new();
        let mut progress = |p: &Progress| reported.push(p.clone());
        let hooks = Hooks { progress: Some(&mut progress), resume: Some(second), ..Hooks::default() };
        let c = train(setup.clone(), hooks).unwrap();
        assert_eq!(outcome_bits(&c), a);
        assert_eq!(reported.len() + 8, c.weight_curve.samples() as usize, "progress continues from the checkpoint");
        assert!(reported[0].steps > all[7].steps() && reported.iter().all(|p| p.steps_per_sec > 0.0));
        // Every other checkpoint, through bytes, resumes to the same outcome too.
        for k in [0, all.len() / 2, all.len() - 1] {
            let back = Checkpoint::from_bytes(&all[k].to_bytes()).unwrap();
            assert_eq!(back, all[k]);
            let hooks = Hooks { resume: Some(back), ..Hooks::default() };
            assert_eq!(outcome_bits(&train(setup.clone(), hooks).unwrap()), a, "resumed at checkpoint {k}");
        }
    }
}

pub(super) const HOUR: Duration = Duration::from_secs(3600);

/// A run with checkpoints every hour and asked for through `now`.
fn train_asking(
    setup: Setup,
    now: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
    checkpoint: &mut dyn FnMut(&Checkpoint),
) -> Outcome {
    let hooks = Hooks {
        progress: Some(progress),
        checkpoint: Some(checkpoint),
        checkpoint_every: HOUR,
        checkpoint_now: Some(now),
        ..Hooks::default()
    };
    train(setup, hooks).unwrap()
}

#[test]
fn checkpoints_are_taken_when_due_or_when_asked_for() {
    let setup = cartpole_setup();
    // Not due within a short run, and not asked for: never taken.
    let mut calls = 0;
    let mut cb = |_: &Checkpoint| calls += 1;
    let hooks = Hooks { checkpoint: Some(&mut cb), checkpoint_every: HOUR, ..Hooks::default() };
    let o = train(setup.clone(), hooks).unwrap();
    assert_eq!(calls, 0);
    let updates = o.weight_curve.samples() as usize;
    assert!(updates >= 10, "{updates} updates");
    // Asked for in the progress report of update k (and cleared when taken): taken once, right
    // after update k, and the run is not disturbed.
    let k = 3;
    let now = AtomicBool::new(false);
    let reports = std::cell::RefCell::new(Vec::new());
    let mut progress = |p: &Progress| {
        reports.borrow_mut().push((p.episodes, p.steps));
        if reports.borrow().len() == k {
            now.store(true, Ordering::Relaxed);
        }
    };
    let mut taken = Vec::new();
    let mut cb = |c: &Checkpoint| {
        taken.push((reports.borrow().len(), c.episodes(), c.steps()));
        now.store(false, Ordering::Relaxed);
    };
    let asked = train_asking(setup.clone(), &now, &mut progress, &mut cb);
    assert_eq!(outcome_bits(&asked), outcome_bits(&o));
    let (episodes, steps) = reports.borrow()[k - 1];
    assert_eq!(taken, vec![(k, episodes, steps)]);
    // Left set: taken after update k and every later one (but the last, unless the budget then
    // ran out mid-rollout).
    let now = AtomicBool::new(false);
    let mut seen = 0;
    let mut progress = |_: &Progress| {
        seen += 1;
        if seen == k {
            now.store(true, Ordering::Relaxed);
        }
    };
    let mut calls = 0;
    let mut cb = |_: &Checkpoint| calls += 1;
    train_asking(setup, &now, &mut progress, &mut cb);
    assert!((updates - k..=updates - k + 1).contains(&calls), "{calls} checkpoints of {updates} updates");
}

#[test]
fn checkpoint_of_another_setup_is_refused() {
    let cfg = tiny();
    let setup = residual_setup(&cfg, Budget::Episodes(60));
    let ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 2)).unwrap();
    assert!(ck.was_taken_with(&cfg));
    assert!(!ck.was_taken_with(&PpoConfig { learning_rate: 7e-4, ..cfg.clone() }));
    let refused = |other: Setup, needle: &str| {
        let hooks = Hooks { resume: Some(ck.clone()), ..Hooks::default() };
        match train(other, hooks) {
            Err(Error::InvalidInput { field, reason }) => {
                assert_eq!(field, "checkpoint");
                assert!(reason.contains(needle), "`{reason}` does not name {needle}");
            }
            Err(e) => panic!("{needle}: {e}"),
            Ok(_) => panic!("{needle}: accepted"),
        }
    };
    refused(
        residual_setup(&PpoConfig { num_envs: 8, ..cfg.clone() }, Budget::Episodes(60)),
        "num_envs: 4 in the checkpoint, 8 in the setup",
    );
    refused(residual_setup(&PpoConfig { num_steps: 16, ..cfg.clone() }, Budget::Episodes(60)), "num_steps");
    refused(residual_setup(&cfg, Budget::Episodes(61)), "budget");
    refused(residual_setup(&PpoConfig { learning_rate: 7e-4, ..cfg.clone() }, Budget::Episodes(60)), "hyperparameters");
    refused(residual_setup(&PpoConfig { hidden: vec![8], ..cfg.clone() }, Budget::Episodes(60)), "hyperparameters");
    refused(Setup { seed: 12, ..setup.clone() }, "seed");
    refused(Setup { tasks: vec![key_task(1)], ..setup.clone() }, "tasks: 2 in the checkpoint, 1 in the setup");
    refused(Setup { tasks: vec![key_task(1), key_task(3)], ..setup.clone() }, "initial modules");
    refused(Setup { weights: vec![0.5, 0.0], ..setup.clone() }, "initial modules");
    refused(Setup { train_weights: false, ..setup.clone() }, "learn_w");
    let mut other_frozen = setup.clone();
    other_frozen.frozen[0].layers[0].bias[0] = 0.5;
    refused(other_frozen, "initial modules");
    refused(cartpole_setup(), "observation_size");
    // The same setup is accepted.
    train(setup, Hooks { resume: Some(ck), ..Hooks::default() }).unwrap();
}

#[test]
fn garbage_is_not_a_checkpoint() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    let good = interrupt_at(&setup, None, 1);
    let rejected = |bytes: &[u8], needle: &str| match Checkpoint::from_bytes(bytes) {
        Err(Error::InvalidInput { field, reason }) => {
            assert_eq!(field, "checkpoint");
            assert!(reason.contains(needle), "`{reason}` does not say {needle}");
        }
        other => panic!("{needle}: {other:?}"),
    };
    rejected(b"", "not a PPO checkpoint");
    rejected(b"{\"theta\": []}", "not a PPO checkpoint");
    rejected(&good[..20], "not a PPO checkpoint");
    let mut v2 = good.clone();
    v2[8] = 3;
    rejected(&v2, "format version 3; this build reads versions 1 to 2");
    rejected(&good[..good.len() - 1], "checksum");
    let mut flipped = good.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 1;
    rejected(&flipped, "checksum");
    // Well-formed but inconsistent contents, or JSON that is not a checkpoint.
    let mut ck = Checkpoint::from_bytes(&good).unwrap();
    ck.theta.pop();
    rejected(&ck.to_bytes(), "theta");
    let mut ck = Checkpoint::from_bytes(&good).unwrap();
    ck.slots[0].task = 2;
    rejected(&ck.to_bytes(), "task index");
    let mut ck = Checkpoint::from_bytes(&good).unwrap();
    ck.format = 7;
    rejected(&ck.to_bytes(), "format version 7");
    let json = b"{}";
    let forged = [&CHECKPOINT_MAGIC[..], &CHECKPOINT_FORMAT.to_le_bytes(), &Sha256::digest(json), json].concat();
    rejected(&forged, "missing field");
    // An impossible environment state is refused when resuming.
    let mut ck = Checkpoint::from_bytes(&good).unwrap();
    ck.slots[1].envs[0].0[0] = 0.0;
    let err = train(setup, Hooks { resume: Some(ck), ..Hooks::default() }).unwrap_err();
    assert!(
        matches!(err, Error::InvalidInput { ref field, ref reason } if field == "checkpoint"
            && reason.contains("slot 1, task 0") && reason.contains("not a free cell")),
        "{err}"
    );
}

#[test]
fn packed_numbers_round_trip_exactly() {
    for n in 0..7 {
        let bytes: Vec<u8> = (0..n).map(|i| (i * 97 + 13) as u8).collect();
        assert_eq!(packed::decode(&packed::encode(&bytes)).unwrap(), bytes);
    }
    assert_eq!(packed::encode(b"Man"), "TWFu");
    assert_eq!(packed::encode(b"Ma"), "TWE=");
    assert_eq!(packed::encode(b"M"), "TQ==");
    for bad in ["TWF", "TW=u", "TQ==TWFu", "T===", "TW!u"] {
        assert!(packed::decode(bad).is_err(), "{bad}");
    }
    let setup = cartpole_setup();
    let ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 4)).unwrap();
    let mut odd = ck.clone();
    odd.slots[0].ret = f32::from_bits(0x3f80_0001);
    odd.slots[0].envs[0].0[1] = f64::from_bits(0x3ff0_0000_0000_0001);
    odd.episodes.add(&[Episode { task: 0, ret: -0.0, length: u32::MAX }], u64::MAX);
    odd.weight_curve.push(u64::MAX, &[1e-45]);
    let back = Checkpoint::from_bytes(&odd.to_bytes()).unwrap();
    assert_eq!(back, odd);
    assert_eq!(back.episodes.recent().back().unwrap().ret.to_bits(), (-0.0f32).to_bits());
    assert_eq!(back.slots[0].envs[0].0[1].to_bits(), 0x3ff0_0000_0000_0001);
    // The serde form is plain JSON too (for callers that embed checkpoints in records).
    let json = serde_json::to_string(&ck).unwrap();
    assert_eq!(serde_json::from_str::<Checkpoint>(&json).unwrap(), ck);
}

/// A FetchTheKey transfer with the default hyperparameters, three frozen 64x64 modules and a
/// residual, with a budget of `budget` episodes, checkpointed after one update and grown to
/// `episodes` episodes of `ep` and `updates` updates (without training for them: the weight
/// curve gets the run's weights again).
fn grown_transfer_checkpoint(
    keys: usize,
    budget: u64,
    episodes: u64,
    ep: Episode,
    updates: u64,
) -> (Setup, Checkpoint) {
    let mut rng = Rng::seed_from_u64(1);
    let mut mlp = || Mlp::orthogonal(&[27, 64, 64, 4], 1.0, Activation::Tanh, &mut rng);
    let setup = Setup {
        frozen: vec![mlp(), mlp(), mlp()],
        trainable: Some(mlp()),
        weights: vec![0.4, 0.3, 0.3, 0.0],
        train_weights: true,
        log_std: None,
        tasks: vec![key_task(keys)],
        budget: Budget::Episodes(budget),
        seed: 1,
        config: PpoConfig::default(),
    };
    let mut ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 1)).unwrap();
    let more = episodes.saturating_sub(ck.episodes()) as usize;
    ck.episodes.add(&vec![ep; more], u64::MAX);
    let w_hat = normalise(&ck.weights);
    for u in ck.weight_curve.samples()..updates {
        ck.weight_curve.push((u + 1) * episodes / updates.max(1), &w_hat);
    }
    (setup, ck)
}

/// The most bytes the episodes and the weight curve of a checkpoint with `modules` modules
/// take, whatever the run's length: full curves and the last 100 episodes, in base64.
fn record_bytes_bound(modules: usize) -> usize {
    let raw = MAX_CURVE_POINTS * ((16 + 8) + (16 + 8 * modules)) + 12 * RECENT_EPISODES;
    raw.div_ceil(3) * 4 + 200
}

#[test]
fn checkpoint_size_does_not_grow_with_the_run() {
    // The FetchTheKey key=3 transfer of section 4.1 (7000 episodes; every episode running to
    // the 200-step limit gives 1367 updates), and the same grown to 1,000,000 episodes.
    let ep = Episode { task: 0, ret: 3.3333333, length: 200 };
    let (_, first) = grown_transfer_checkpoint(3, 1_000_000, 1, ep.clone(), 1);
    let fixed = first.to_bytes().len();
    for (episodes, updates) in [(7000, 1367), (999_999, 195_313)] {
        let (_, ck) = grown_transfer_checkpoint(3, 1_000_000, episodes, ep.clone(), updates);
        let size = ck.to_bytes().len();
        assert!(size <= fixed + record_bytes_bound(4), "{episodes} episodes: {size} bytes, {fixed} after one update");
        assert!(ck.episodes.curve().points().len() <= MAX_CURVE_POINTS);
        assert_eq!((ck.episodes(), ck.weight_curve.samples()), (episodes, updates));
        assert_eq!(Checkpoint::from_bytes(&ck.to_bytes()).unwrap(), ck);
    }
}

#[test]
fn bad_config_is_rejected_with_the_field() {
    let cfg = PpoConfig { minibatches: 0, ..PpoConfig::default() };
    assert!(matches!(cfg.validate(), Err(Error::InvalidParameter { ref name, .. }) if name == "minibatches"));
    let cfg = PpoConfig { gamma: 1.5, ..PpoConfig::default() };
    assert!(matches!(cfg.validate(), Err(Error::InvalidParameter { ref name, .. }) if name == "gamma"));
    let cfg: std::result::Result<PpoConfig, _> = serde_json::from_str(r#"{"learning_rat": 1}"#);
    assert!(cfg.is_err(), "unknown hyperparameter names are refused");
}

#[test]
fn format_1_checkpoints_are_converted_on_load() {
    // The second checkpoint of `residual_setup` with the tiny hyperparameters in format 1 (every
    // episode and the whole weight history), as the engine's own base64 encoder wrote it before
    // the `base64` crate replaced it.
    let old: &[u8] = include_bytes!("testdata/checkpoint-v1.bin");
    assert_eq!(old[8], 1, "a format-1 checkpoint");
    let ck = Checkpoint::from_bytes(old).unwrap();
    assert_eq!(ck.steps(), 2 * 4 * 32, "two rollouts of 4 environments and 32 steps");
    assert_eq!(ck.weight_curve.samples(), 2, "two updates");
    // Its episodes and weight history, read from its JSON here, are in the record and the curve.
    let json: serde_json::Value = serde_json::from_slice(&old[8 + 4 + 32..]).unwrap();
    let field = |k: &str| packed::decode(json[k].as_str().unwrap()).unwrap();
    let u32_at = |c: &[u8]| u32::from_le_bytes(c[..4].try_into().unwrap());
    let episodes: Vec<(u32, f32)> =
        field("episodes").chunks_exact(12).map(|c| (u32_at(c), f32::from_bits(u32_at(&c[4..])))).collect();
    assert!(episodes.len() < RECENT_EPISODES);
    assert_eq!(ck.episodes(), episodes.len() as u64);
    assert!(ck.episodes.recent().iter().map(|e| (e.task as u32, e.ret)).eq(episodes.iter().copied()));
    let history = field("weight_history");
    let first: Vec<f64> = (0..2).map(|k| f32::from_bits(u32_at(&history[12 + 4 * k..])) as f64).collect();
    assert_eq!(ck.weight_curve.points()[0].mean(), first);
    // Converted, it is a format-2 checkpoint, and it resumes.
    assert_eq!(&ck.to_bytes()[8..12], &CHECKPOINT_FORMAT.to_le_bytes());
    assert_eq!(Checkpoint::from_bytes(&ck.to_bytes()).unwrap(), ck);
    // It was written before the entropy schedule existed, by a run with a constant coefficient,
    // and with the learning rates of the defaults then (CleanRL's, `w` at the module's rate).
    let then = PpoConfig { learning_rate: super::CLEANRL_LEARNING_RATE, weight_lr_scale: 1.0, ..tiny() };
    let constant = PpoConfig { entropy_anneal: 0.0, ..then.clone() };
    assert!(ck.was_taken_with(&constant) && !ck.was_taken_with(&tiny()));
    let setup = residual_setup(&constant, Budget::Episodes(60));
    let o = train(setup.clone(), Hooks { resume: Some(ck.clone()), ..Hooks::default() }).unwrap();
    assert_eq!(o.episodes.count(), 60);
    let annealed = residual_setup(&then, Budget::Episodes(60));
    assert!(
        train(annealed, Hooks { resume: Some(ck), ..Hooks::default() }).is_err(),
        "another schedule is another run"
    );
}

#[test]
fn a_trainer_runs_any_env_batch() {
    let setup = residual_setup(&tiny(), Budget::Episodes(20));
    let a = outcome_bits(&train(setup.clone(), Hooks::default()).unwrap());
    let envs = LocalEnvs::new(&setup.tasks, 4, setup.seed).unwrap();
    let b = Trainer::with_envs(setup.clone(), Box::new(envs)).unwrap().run(Hooks::default()).unwrap();
    assert_eq!(outcome_bits(&b), a, "the same run through with_envs");
    let wrong = LocalEnvs::new(&setup.tasks, 3, setup.seed).unwrap();
    let err = Trainer::with_envs(setup, Box::new(wrong)).err().unwrap();
    assert!(matches!(err, Error::InvalidParameter { ref name, .. } if name == "num_envs"), "{err}");
}

#[test]
fn local_envs_report_steps_and_episodes() {
    let tasks = [cartpole_task()];
    let mut envs = LocalEnvs::new(&tasks, 3, 1).unwrap();
    assert_eq!((envs.num_envs(), envs.observation_size()), (3, 4));
    assert_eq!(envs.observations().len(), 12);
    let (mut finished, mut steps) = (Vec::new(), 0u32);
    while finished.len() < 5 {
        let before = envs.observations().to_vec();
        let step = envs.step(&[Action::Discrete(0), Action::Discrete(1), Action::Discrete(0)]).unwrap().clone();
        steps += 1;
        assert_eq!(step.rewards.len(), 3);
        for e in 0..3 {
            let done = step.terminated[e] || step.truncated[e];
            // A running episode moved on; an ended one restarted (a new first observation).
            assert_ne!(&envs.observations()[e * 4..e * 4 + 4], &before[e * 4..e * 4 + 4], "step {steps}, env {e}");
            if !done {
                assert!(step.rewards[e] > 0.0);
            }
        }
        finished.extend(step.finished.iter().cloned());
    }
    // Every episode pushed the pole one way: it falls over after a few steps, each rewarded 1.
    assert!(finished.iter().all(|e| e.task == 0 && e.length >= 1 && e.ret == e.length as f32), "{finished:?}");
    let total: u32 = finished.iter().map(|e| e.length).sum();
    assert!(total <= 3 * steps);
}

#[test]
fn a_trainer_resumes_only_through_restore() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    let ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 1)).unwrap();
    let hooks = Hooks { resume: Some(ck.clone()), ..Hooks::default() };
    let err = Trainer::new(setup.clone()).unwrap().run(hooks).unwrap_err();
    assert!(matches!(err, Error::InvalidParameter { ref name, .. } if name == "resume"), "{err}");
    // Restored, it checkpoints what it was restored from.
    assert!(Trainer::restore(setup, ck.clone()).unwrap().checkpoint().same_state(&ck));
}

/// Not a test but a measurement (run with `--ignored --nocapture`): the size of the checkpoint
/// of a FetchTheKey key=1 transfer with 1,000- and 1,000,000-episode budgets, one episode before
/// the end (about 100 steps per episode, 1024 steps per update), and the time to build it
/// (`Trainer::checkpoint`), encode it and write it to a file (`write_atomic`, fsync included).
/// The episode history is grown to those counts rather than trained for.
#[test]
#[ignore = "a measurement; prints figures"]
fn measure_checkpoint_cost_by_run_length() {
    let ep = Episode { task: 0, ret: 7.5, length: 100 };
    let dir = tempfile::tempdir().unwrap();
    for budget in [1_000u64, 1_000_000] {
        let episodes = budget - 1;
        let (setup, ck) = grown_transfer_checkpoint(1, budget, episodes, ep.clone(), (episodes * 100).div_ceil(1024));
        let trainer = Trainer::restore(setup, ck.clone()).unwrap();
        let path = dir.path().join(format!("checkpoint-{budget}"));
        let t = std::time::Instant::now();
        let built = trainer.checkpoint();
        let build_time = t.elapsed();
        let bytes = built.to_bytes();
        let encode_time = t.elapsed() - build_time;
        crate::files::write_atomic(&path, &bytes).unwrap();
        let total = t.elapsed();
        let t = std::time::Instant::now();
        let back = Checkpoint::from_bytes(&std::fs::read(&path).unwrap()).unwrap();
        let decode_time = t.elapsed();
        assert!(back.same_state(&ck));
        println!(
            "budget {budget}: {episodes} episodes, {} updates: {} bytes; build {build_time:?}, to_bytes \
             {encode_time:?}, build+encode+write {total:?}; read+from_bytes {decode_time:?}",
            ck.weight_curve.samples(),
            bytes.len(),
        );
    }
}
