use prr_engine::bench::*;
use prr_engine::ppo::Budget;
fn main() {
    let steps: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let envs: usize = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(4);
    let seed: u64 = std::env::args().nth(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let mut cfg = cleanrl_cartpole();
    cfg.num_envs = envs;
    let t = time_training(&cartpole_task(), &cfg, Budget::Steps(steps), seed).unwrap();
    println!(
        "seed {seed} steps {} in {:.2}s = {:.0} steps/s; to475 {:?}; last100 {}",
        t.steps,
        t.seconds,
        t.steps_per_sec(),
        steps_to_mean(&t.episodes, 475.0),
        prr_engine::ppo::recent_mean(&t.episodes, 100)
    );
}
