//! quantize_gptq: post-training quantization of the decision LM. [`gptq`] is
//! the solver for one linear layer (with [`quant`], the quantizer, and
//! [`gptq::rtn`], the round-to-nearest baseline); [`layer`] runs it on a
//! safetensors file; [`model`] calibrates a whole model layer by layer;
//! [`checkpoint`] writes the GPTQ checkpoint (the layout itself, shared with
//! the runtime, is `bevpilot_core::gptq_format`); [`eval`] compares FP32,
//! GPTQ and RTN; [`stage`] runs the stage; [`bench`] times the Hessian and
//! the solver at real-model widths.

pub mod bench;
pub mod checkpoint;
pub mod error;
pub mod eval;
pub mod gptq;
pub mod layer;
pub mod model;
pub mod quant;
pub mod stage;

pub use error::{Error, Result};
