//! The Llama / Qwen2 causal language model: configuration, model, and Hugging
//! Face checkpoint directories.

pub mod checkpoint;
pub mod config;
pub mod files;
pub mod model;

pub use checkpoint::{load_dir, save_dir};
pub use config::LlmConfig;
pub use model::{CausalLm, DecoderLayer, KvCache, LayerTrace};
