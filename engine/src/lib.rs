//! prr-engine: the Policy Residual Representation library (Zhou et al., IJCAI 2019).
//!
//! - [`stack`]: the PRR model: modules in levels, masks, per-task weight vectors (section 3.1).
//! - [`env`](mod@env): environments behind one trait (FetchTheKey, CartPole).
//! - [`ppo`] and [`algo`]: PPO and the paper's Algorithms 1, 2 and 3 plus the baselines.
//! - [`artifact`], [`onnx`], [`runtime`]: model folders, ONNX export, ONNX Runtime inference.
//! - [`runner`]: the FetchTheKey experiment of section 4.1; [`evaluate`]: greedy and sampled
//!   evaluation of a task.
//! - [`rng`]: every random stream and sub-run seed, named; [`files`]: durable writes.

pub mod algo;
pub mod artifact;
pub mod baselines;
pub mod bench;
pub mod env;
pub mod error;
pub mod evaluate;
pub mod files;
pub mod mlp;
pub mod onnx;
pub mod plot;
pub mod ppo;
pub mod rng;
pub mod runner;
pub mod runtime;
/// Action spaces and actions (defined in prr-types, which the client shares without the engine).
pub use prr_types::space;
pub mod stack;
pub mod torch;

pub use error::{Error, Result};
