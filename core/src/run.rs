//! The run directory: every stage reads its inputs from it and writes its
//! own sub-directory, and this is the one place that names them.
//!
//! ```text
//! RUN/data      dataset-gen      RUN/sft/data   sft-lora data
//! RUN/bev       train-bev        RUN/base       sft-lora base
//! RUN/sft       sft-lora train   RUN/gptq       quantize-gptq
//! RUN/agent     deploy package   RUN/eval       deploy eval
//! ```

use std::path::{Path, PathBuf};

use crate::preset::Preset;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// `run`, or `runs/<preset>` when none is given.
    pub fn or_default(run: Option<&Path>, preset: Preset) -> Self {
        Self::new(
            run.map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from("runs").join(preset.name())),
        )
    }

    /// The dataset: frames, labels, driving logs, manifest.
    pub fn data(&self) -> PathBuf {
        self.root.join("data")
    }

    /// The detector.
    pub fn bev(&self) -> PathBuf {
        self.root.join("bev")
    }

    /// The SFT records (train.jsonl, val.jsonl).
    pub fn sft_data(&self) -> PathBuf {
        self.sft().join("data")
    }

    /// The SFT records with the simplified prompt.
    pub fn sft_data_simplified(&self) -> PathBuf {
        self.sft().join("data_simplified")
    }

    /// The built-in base model (an HF model directory).
    pub fn base(&self) -> PathBuf {
        self.root.join("base")
    }

    /// LoRA SFT: adapter/, merged/, metrics.
    pub fn sft(&self) -> PathBuf {
        self.root.join("sft")
    }

    /// The merged SFT model (an HF model directory).
    pub fn sft_merged(&self) -> PathBuf {
        self.sft().join("merged")
    }

    /// The GPTQ Int4 model.
    pub fn gptq(&self) -> PathBuf {
        self.root.join("gptq")
    }

    /// The agent bundle.
    pub fn agent(&self) -> PathBuf {
        self.root.join("agent")
    }

    /// The closed-loop evaluation.
    pub fn eval(&self) -> PathBuf {
        self.root.join("eval")
    }
}

impl std::fmt::Display for RunDir {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.root.display())
    }
}
