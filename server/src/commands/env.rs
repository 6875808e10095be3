//! `prrd env render`.
use clap::Subcommand;
use rand::SeedableRng;

use prr_engine::env::Rng;

use super::env_spec;

/// `prrd env ...`.
#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Prints an environment's map after a reset, as ASCII.
    Render {
        /// Environment id: `fetch-the-key`, `cartpole`, `pendulum` or `swimmer-gather`.
        id: String,
        /// Number of keys (FetchTheKey).
        #[arg(long)]
        keys: Option<usize>,
        /// Further parameters, `name=value`.
        #[arg(long = "param", value_name = "NAME=VALUE")]
        params: Vec<String>,
        /// Reset seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// Runs `prrd env ...`.
pub fn run(cmd: EnvCommand) -> anyhow::Result<i32> {
    match cmd {
        EnvCommand::Render { id, keys, mut params, seed } => {
            if let Some(k) = keys {
                params.insert(0, format!("keys={k}"));
            }
            let mut env = env_spec(&id, &params)?.make()?;
            let mut obs = vec![0.0; env.observation_size()];
            env.reset(&mut Rng::seed_from_u64(seed), &mut obs);
            println!("{}", env.render());
            Ok(0)
        }
    }
}
