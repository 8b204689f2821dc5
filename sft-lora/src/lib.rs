//! sft_lora: the decision language model of bevpilot. [`llm`] is a Llama /
//! Qwen2 decoder in burn that reads and writes Hugging Face model directories
//! and matches transformers' outputs; [`base`] pretrains the built-in base
//! model; [`sftdata`] turns driving logs into chat records; [`train`]
//! fine-tunes with LoRA; [`eval`] scores constrained decoding; [`stage`] runs
//! the whole stage over a run directory.

pub mod adjust;
pub mod base;
pub mod bench;
pub mod chat;
pub mod control;
pub mod counterfactual;
pub mod error;
pub mod eval;
pub mod grammar;
pub mod hub;
pub mod llm;
pub mod lora;
pub mod prompt;
pub mod scenes;
pub mod sft;
pub mod sftdata;
pub mod stage;
pub mod tokenizer;
pub mod train;

pub use error::{Error, Result};
