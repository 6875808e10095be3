//! The Gaussian path of PPO on Pendulum: it learns, it normalises as documented, it resumes
//! exactly.
use super::*;
use crate::bench::pendulum_task;

/// Mean return of the last 100 episodes of a Pendulum PPO_SCRATCH run of `steps` with `cfg`.
fn pendulum_run(cfg: &PpoConfig, steps: u64, seed: u64) -> (f32, Outcome) {
    let mut episodes = Vec::new();
    let mut keep = |finished: &[Episode]| episodes.extend_from_slice(finished);
    let hooks = Hooks { episodes: Some(&mut keep), ..Hooks::default() };
    let (_, o) = crate::algo::ppo_scratch(&pendulum_task(), Budget::Steps(steps), seed, cfg, hooks).unwrap();
    (recent_mean(&episodes, 100), o)
}

/// Exploration of budgets and hyperparameters (not part of the suite):
/// `PRR_PENDULUM="steps seeds num_envs num_steps minibatches epochs lr gamma" cargo test -p prr-engine --lib
/// continuous_tests::explore -- --ignored --nocapture`.
#[test]
#[ignore]
fn explore() {
    let spec = std::env::var("PRR_PENDULUM").unwrap_or_else(|_| "100000 3 4 512 8 10 0.001 0.9".into());
    let v: Vec<f64> = spec.split_whitespace().map(|x| x.parse().unwrap()).collect();
    let cfg = PpoConfig {
        num_envs: v[2] as usize,
        num_steps: v[3] as usize,
        minibatches: v[4] as usize,
        epochs: v[5] as usize,
        learning_rate: v[6],
        gamma: v[7],
        entropy_coef: 0.0,
        ..PpoConfig::default()
    };
    for seed in 1..=v[1] as u64 {
        let t0 = std::time::Instant::now();
        let (last, o) = pendulum_run(&cfg, v[0] as u64, seed);
        let s = o.log_std.unwrap()[0];
        println!("seed {seed}: last-100 mean {last:.1}, log_std {s:.3}, {:.1} s", t0.elapsed().as_secs_f64());
    }
}
