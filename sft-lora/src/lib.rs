//! sft_lora: the decision language model of bevpilot. So far: [`llm`], a
//! Llama / Qwen2 decoder in burn that reads and writes Hugging Face model
//! directories and matches transformers' outputs.

pub mod error;
pub mod llm;

pub use error::{Error, Result};
