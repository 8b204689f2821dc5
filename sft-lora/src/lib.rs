//! sft_lora: the decision language model of bevpilot. So far: [`llm`], a
//! Llama / Qwen2 decoder in burn that reads and writes Hugging Face model
//! directories and matches transformers' outputs.

pub mod base;
pub mod control;
pub mod error;
pub mod grammar;
pub mod llm;
pub mod lora;
pub mod prompt;
pub mod scenes;
pub mod sft;
pub mod sftdata;
pub mod tokenizer;

pub use error::{Error, Result};
