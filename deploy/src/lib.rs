//! deploy: bevpilot's runtime and its evaluation.
//!
//! - [`engine`]: the CPU inference engine for the decision LM, over the
//!   Int4 weights of a GPTQ directory or the f32 weights of an HF directory,
//!   with a KV cache, a prefix cache and constrained decoding. It does not
//!   use burn: it reads safetensors and the GPTQ layout itself.
//! - [`detector`]: the BEV detector on the engine's kernels (weights from
//!   train-bev's burn model, BatchNorm folded, im2col convolutions).
//! - [`bundle`]: the self-contained agent directory, `package` and `verify`.
//! - [`agent`]: detector -> tracker -> scene -> prompt -> LM -> command, and
//!   the expert methods and the safety layer beside it.
//! - [`closed_loop`]: driving an episode in the simulator with real latency;
//!   [`metrics`]: per-episode metrics and success criteria; [`eval`]: trials,
//!   groups, statistics, shards, and [`checkpoint`] the finished episodes
//!   of a stopped one; [`dagger`]: DAgger rounds (the agent
//!   drives, the expert labels); [`stage`]: the pipeline stages.
//! - [`serve`]: the agent behind a JSON-lines protocol; [`picture`] and
//!   [`font`]: episodes as annotated GIFs.
//! - [`bench`]: `bevpilot bench llm` and `bevpilot bench kernels`.

pub mod agent;
pub mod bench;
pub mod bundle;
pub mod checkpoint;
pub mod closed_loop;
pub mod dagger;
pub mod detector;
pub mod engine;
pub mod error;
pub mod eval;
pub mod font;
pub mod metrics;
pub mod picture;
pub mod serve;
pub mod stage;

pub use agent::{Agent, Decision, Intervention, Method, Observation};
pub use engine::Engine;
pub use error::{Error, Result};
