//! Bad checkpoints give errors that name the file and the field or tensor.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use sft_lora::llm::{load_dir, save_dir, CausalLm, LlmConfig};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf-tiny/llama-tiny")
}

fn scratch(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("bevpilot-llm-errors-{name}-"))
        .tempdir()
        .unwrap()
}

#[test]
fn mismatched_head_counts_name_the_field() {
    let tmp = scratch("heads");
    let dir = tmp.path();
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("config.json")).unwrap()).unwrap();
    v["num_key_value_heads"] = 3.into();
    std::fs::write(dir.join("config.json"), v.to_string()).unwrap();
    std::fs::copy(fixture().join("model.safetensors"), dir.join("model.safetensors")).unwrap();
    let err = load_dir(dir, &Device::flex()).unwrap_err().to_string();
    assert!(
        err.contains("config.json") && err.contains("num_key_value_heads"),
        "{err}"
    );
}

#[test]
fn a_wrongly_shaped_tensor_is_named() {
    let tmp = scratch("shape");
    let dir = tmp.path();
    let mut cfg = LlmConfig::load(&fixture().join("config.json")).unwrap();
    // Weights of a model with a narrower MLP under the original config.
    let original = cfg.clone();
    cfg.intermediate_size = 96;
    save_dir(&CausalLm::new(&cfg, &Device::flex()), &cfg, dir).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::to_string(&original).unwrap()).unwrap();
    let err = load_dir(dir, &Device::flex()).unwrap_err().to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("model.layers.0.mlp.gate_proj.weight"),
        "{err}"
    );
    assert!(err.contains("[176, 64]") && err.contains("[96, 64]"), "{err}");
}

#[test]
fn missing_weights_and_unknown_architectures_are_clear() {
    let tmp = scratch("missing");
    let dir = tmp.path();
    std::fs::copy(fixture().join("config.json"), dir.join("config.json")).unwrap();
    let err = load_dir(dir, &Device::flex()).unwrap_err().to_string();
    assert!(err.contains("model.safetensors"), "{err}");
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("config.json")).unwrap()).unwrap();
    v["model_type"] = "gpt2".into();
    std::fs::write(dir.join("config.json"), v.to_string()).unwrap();
    let err = load_dir(dir, &Device::flex()).unwrap_err().to_string();
    assert!(err.contains("model_type") && err.contains("gpt2"), "{err}");
}
