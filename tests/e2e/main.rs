//! End-to-end tests of the `bevpilot` binary on the `tiny` preset.

mod harness;

mod cli;
mod dataset;
mod deploy;
mod quantize_gptq;
mod sft_lora;
mod train_bev;
