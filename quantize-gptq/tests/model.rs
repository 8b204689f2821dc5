//! Whole-model quantization of the tiny HF Llama fixture: the checkpoint
//! loads back to the in-memory weights bit for bit, in the GPTQ layout, and
//! a rerun resumes from the finished layers.

use std::path::{Path, PathBuf};

use bevpilot_core::tensors::Reader;
use bevpilot_core::train::weights::export_tensors;
use burn::tensor::Device;
use quantize_gptq::checkpoint;
use quantize_gptq::gptq::GptqConfig;
use quantize_gptq::model::{quantize_model, Method};
use rand::{Rng, SeedableRng};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../sft-lora/tests/fixtures/hf-tiny/llama-tiny")
}

fn scratch(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("bevpilot-gptq-{name}-"))
        .tempdir()
        .unwrap()
}

#[test]
fn checkpoint_round_trip_and_per_layer_resume() {
    let device = Device::flex();
    let (cfg, model) = sft_lora::llm::load_dir(&fixture(), &device).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let calib: Vec<Vec<u32>> = (0..8)
        .map(|_| (0..32).map(|_| rng.random_range(0..512)).collect())
        .collect();
    let gcfg = GptqConfig {
        group_size: 16,
        ..GptqConfig::default()
    };
    let tmp = scratch("roundtrip");
    let dir = tmp.path();
    let partial = dir.join("partial");
    let q = quantize_model(
        model.clone(),
        &calib,
        &gcfg,
        Method::Gptq,
        Some(&partial),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(q.linears.len(), 7 * cfg.num_hidden_layers);
    let qc = checkpoint::quantize_config(&gcfg, q.v1, false);
    let out = dir.join("gptq");
    // The fixture has no tokenizer; the writer copies whatever files it is given.
    std::fs::write(dir.join("tokenizer.json"), "{}").unwrap();
    sft_lora::control::ControlSpec::default().save(dir).unwrap();
    checkpoint::save(&out, &cfg, &q.model, &q.linears, &qc, dir).unwrap();
    let loaded = checkpoint::load(&out, &device).unwrap();
    assert_eq!(export_tensors(&loaded.model), export_tensors(&q.model));
    // The GPTQ layout, with HF names.
    let bytes = std::fs::read(out.join("model.safetensors")).unwrap();
    let path = out.join("model.safetensors");
    let r = Reader::new(&bytes, &path).unwrap();
    let (s, _) = r.i32("model.layers.0.mlp.down_proj.qweight", 2).unwrap();
    assert_eq!(s, vec![176 * 4 / 32, 64]); // [in * bits / 32, out]
    let (s, _) = r.i32("model.layers.1.self_attn.k_proj.qzeros", 2).unwrap();
    assert_eq!(s, vec![64 / 16, 32 * 4 / 32]); // [groups, out * bits / 32]
    assert!(r.has("model.embed_tokens.weight") && !r.has("model.layers.0.self_attn.q_proj.weight"));
    let qj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("quantize_config.json")).unwrap()).unwrap();
    assert_eq!(qj["quant_method"], "gptq");
    assert_eq!(qj["group_size"], 16);
    let cj: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(cj["quantization_config"]["bits"], 4);
    // Quantization moved the weights, but not far.
    let (fp, qt) = (export_tensors(&model), export_tensors(&q.model));
    let w = "model.layers.0.self_attn.q_proj.weight";
    assert_ne!(fp[w], qt[w]);
    let d = fp[w]
        .values
        .iter()
        .zip(&qt[w].values)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(d < 0.05, "max weight change {d}");
    // A second run finds every layer finished and restores it unchanged.
    let again = quantize_model(model, &calib, &gcfg, Method::Gptq, Some(&partial), &mut |_, _| {}).unwrap();
    assert!(again.layer_seconds.iter().all(|&t| t == 0.0));
    assert_eq!(export_tensors(&again.model), export_tensors(&q.model));
    assert_eq!(again.linears, q.linears);
}

#[test]
fn layer_mode_needs_x_or_h() {
    let tmp = scratch("layer");
    let dir = tmp.path();
    let w = bevpilot_core::tensors::Out::f32("W", vec![2, 32], &[0.5; 64]);
    let input = dir.join("w.safetensors");
    let bytes = bevpilot_core::tensors::serialize(&[w], Default::default(), &input).unwrap();
    std::fs::write(&input, bytes).unwrap();
    let err = quantize_gptq::layer::run(&input, &dir.join("o.safetensors"), &GptqConfig::default(), false, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("w.safetensors") && err.contains("`X`") && err.contains("`H`"),
        "{err}"
    );
}
