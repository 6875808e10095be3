//! prr-engine: the Policy Residual Representation library (Zhou et al., IJCAI 2019).
//!
//! - [`stack`]: the PRR model: modules in levels, masks, per-task weight vectors (section 3.1);
//!   [`torch`]: the same combination as tensors; [`mlp`]: a module's network; [`space`]:
//!   discrete and continuous action spaces.
//! - [`env`](mod@env): environments behind one trait (FetchTheKey, CartPole, Pendulum,
//!   SwimmerGather on MuJoCo) and the seam for environments that games step remotely.
//! - [`ppo`] and [`algo`]: PPO (discrete and Gaussian) and the paper's Algorithms 1, 2 and 3
//!   with the transfer baselines; [`baselines`]: MLSH, MAML and MAESN.
//! - [`artifact`], [`onnx`], [`runtime`]: model folders, ONNX export, ONNX Runtime inference.
//! - [`runner`]: the experiments of sections 4.1 (FetchTheKey) and 4.2 (SwimmerGather), one
//!   protocol and one report; [`evaluate`]: greedy and sampled evaluation of a task;
//!   [`bench`]: training throughput; [`plot`]: PNG line charts.
//! - [`rng`]: every random stream and sub-run seed, named; [`files`]: durable writes;
//!   [`error`]: the engine's errors.
//!
//! Feature `train` (on by default) brings libtorch (tch) and MuJoCo and what needs them: [`torch`],
//! [`ppo`], [`algo`], [`baselines`], [`runner`], [`bench`], [`plot`] and SwimmerGather. Without
//! it the engine keeps what serving needs: [`artifact`], [`onnx`], [`runtime`], [`stack`],
//! [`mlp`], the other environments and [`evaluate`].

#[cfg(feature = "train")]
pub mod algo;
pub mod artifact;
#[cfg(feature = "train")]
pub mod baselines;
#[cfg(feature = "train")]
pub mod bench;
pub mod env;
pub mod error;
pub mod evaluate;
pub mod files;
pub mod mlp;
pub mod onnx;
#[cfg(feature = "train")]
pub mod plot;
#[cfg(feature = "train")]
pub mod ppo;
pub mod rng;
#[cfg(feature = "train")]
pub mod runner;
pub mod runtime;
/// Action spaces and actions (defined in prr-types, which the client shares without the engine).
pub use prr_types::space;
pub mod stack;
#[cfg(feature = "train")]
pub mod torch;

pub use error::{Error, Result};
