//! deploy: bevpilot's runtime.
//!
//! - [`engine`]: the CPU inference engine for the decision LM, over the
//!   Int4 weights of a GPTQ directory or the f32 weights of an HF directory,
//!   with a KV cache, a prefix cache and constrained decoding. It does not
//!   use burn: it reads safetensors and the GPTQ layout itself.
//! - [`bench`]: `bevpilot bench llm` (burn FP32 against the engine's FP32,
//!   Int4 and W4A8) and `bevpilot bench kernels`.

pub mod bench;
pub mod engine;
pub mod error;

pub use engine::Engine;
pub use error::{Error, Result};
