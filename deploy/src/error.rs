//! Typed errors of the runtime; each names the file (and the tensor or
//! field) it is about.

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// I/O, configuration and tensor-file errors.
    #[error(transparent)]
    Core(#[from] bevpilot_core::Error),
    /// Tokenizer, model-config and record errors.
    #[error(transparent)]
    Sft(#[from] sft_lora::Error),
    /// The detector.
    #[error(transparent)]
    Bev(#[from] train_bev::Error),
    /// The simulator and datasets.
    #[error(transparent)]
    Data(#[from] dataset_gen::Error),
    /// Reading a GPTQ directory back into burn (the benchmark's reference).
    #[error(transparent)]
    Gptq(#[from] quantize_gptq::Error),
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
