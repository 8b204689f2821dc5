//! `config.json` of a Hugging Face Llama or Qwen2 checkpoint. Keys this crate
//! does not use are kept and written back, so a round trip loses nothing.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// `rope_parameters` (transformers 5 form).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeParameters {
    pub rope_theta: f64,
    #[serde(default = "default_rope_type")]
    pub rope_type: String,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_rope_type() -> String {
    "default".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LlmConfig {
    #[serde(default)]
    pub architectures: Vec<String>,
    /// `llama` or `qwen2`.
    pub model_type: String,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    /// Defaults to `num_attention_heads` (no grouping).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_key_value_heads: Option<usize>,
    /// Defaults to `hidden_size / num_attention_heads`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_dim: Option<usize>,
    pub rms_norm_eps: f64,
    /// RoPE base, classic form (top level).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_theta: Option<f64>,
    /// RoPE base, transformers 5 form.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<RopeParameters>,
    #[serde(default = "default_positions")]
    pub max_position_embeddings: usize,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    /// Llama's switch for q/k/v/o biases; Qwen2 always has q/k/v biases.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attention_bias: Option<bool>,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bos_token_id: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eos_token_id: Option<serde_json::Value>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_positions() -> usize {
    2048
}

fn default_act() -> String {
    "silu".into()
}

impl LlmConfig {
    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim
            .unwrap_or(self.hidden_size / self.num_attention_heads.max(1))
    }

    /// RoPE base from either place it may be written (10000 when absent).
    pub fn rope_base(&self) -> f64 {
        self.rope_parameters
            .as_ref()
            .map(|r| r.rope_theta)
            .or(self.rope_theta)
            .unwrap_or(10000.0)
    }

    /// Whether q/k/v projections carry biases.
    pub fn qkv_bias(&self) -> bool {
        self.model_type == "qwen2" || self.attention_bias.unwrap_or(false)
    }

    /// Whether the output projection carries a bias (Llama with attention_bias).
    pub fn o_bias(&self) -> bool {
        self.model_type == "llama" && self.attention_bias.unwrap_or(false)
    }

    /// Checks what the model relies on; the error names the field.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let fail = |field: &str, message: String| {
            Err(Error::Config {
                path: path.to_path_buf(),
                field: field.into(),
                message,
            })
        };
        if self.model_type != "llama" && self.model_type != "qwen2" {
            return fail(
                "model_type",
                format!("expected `llama` or `qwen2`, found `{}`", self.model_type),
            );
        }
        if self.hidden_act != "silu" {
            return fail(
                "hidden_act",
                format!("only `silu` is supported, found `{}`", self.hidden_act),
            );
        }
        for (field, v) in [
            ("vocab_size", self.vocab_size),
            ("hidden_size", self.hidden_size),
            ("intermediate_size", self.intermediate_size),
            ("num_hidden_layers", self.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads),
        ] {
            if v == 0 {
                return fail(field, "must be at least 1".into());
            }
        }
        let kv = self.kv_heads();
        if kv == 0 || !self.num_attention_heads.is_multiple_of(kv) {
            return fail(
                "num_key_value_heads",
                format!(
                    "{kv} does not divide num_attention_heads = {}",
                    self.num_attention_heads
                ),
            );
        }
        if self.head_dim.is_none() && !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return fail(
                "num_attention_heads",
                format!(
                    "{} does not divide hidden_size = {} (and no head_dim is given)",
                    self.num_attention_heads, self.hidden_size
                ),
            );
        }
        if !self.head_dim().is_multiple_of(2) {
            return fail(
                "head_dim",
                format!("RoPE needs an even head_dim, found {}", self.head_dim()),
            );
        }
        if let Some(r) = &self.rope_parameters {
            if r.rope_type != "default" {
                return fail(
                    "rope_parameters.rope_type",
                    format!("only `default` RoPE is supported, found `{}`", r.rope_type),
                );
            }
        }
        if self.rms_norm_eps.is_nan() || self.rms_norm_eps <= 0.0 {
            return fail("rms_norm_eps", "must be positive".into());
        }
        Ok(())
    }

    /// Reads and validates `config.json`.
    pub fn load(path: &Path) -> Result<Self> {
        let value = bevpilot_core::config::read_json(path)?;
        let cfg: Self = bevpilot_core::config::from_value(value, &path.display().to_string())?;
        cfg.validate(path)?;
        Ok(cfg)
    }
}

/// RoPE's inverse frequencies base^(-2i / head_dim), i < head_dim / 2, in f32.
pub fn inv_freq(head_dim: usize, base: f64) -> Vec<f32> {
    (0..head_dim / 2)
        .map(|i| 1.0 / (base as f32).powf(2.0 * i as f32 / head_dim as f32))
        .collect()
}
