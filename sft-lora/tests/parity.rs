//! Parity with Hugging Face transformers on two random tiny checkpoints
//! (Llama with an untied head, Qwen2 with tied embeddings and q/k/v biases):
//! logits and hidden states within 1e-4, greedy continuations exactly, with
//! and without the KV cache; a save/load round trip keeps every output.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Int, Tensor, TensorData};
use safetensors::SafeTensors;
use sft_lora::llm::{load_dir, save_dir, CausalLm, KvCache};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/hf-tiny")
        .join(name)
}

struct Reference {
    input_ids: Vec<i64>,
    logits: Vec<f32>,
    embedded: Vec<f32>,
    last: Vec<f32>,
    prompt: Vec<i64>,
    greedy: Vec<i64>,
}

fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn i64s(st: &SafeTensors, name: &str) -> Vec<i64> {
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn reference(name: &str) -> Reference {
    let bytes = std::fs::read(fixture(name).join("reference.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    Reference {
        input_ids: i64s(&st, "input_ids"),
        logits: f32s(&st, "logits"),
        embedded: f32s(&st, "hidden_states_after_embed"),
        last: f32s(&st, "hidden_states_last"),
        prompt: i64s(&st, "greedy_prompt"),
        greedy: i64s(&st, "greedy_output"),
    }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn check(model: &CausalLm, r: &Reference, device: &Device, name: &str) {
    let tokens = Tensor::<2, Int>::from_data(TensorData::new(r.input_ids.clone(), [2, 24]), device);
    let h = model.hidden(tokens.clone(), None);
    assert!(max_diff(&values(h.embedded), &r.embedded) < 1e-5, "{name}: embedding");
    assert!(
        max_diff(&values(h.last.clone()), &r.last) < 1e-4,
        "{name}: final hidden states"
    );
    let d = max_diff(&values(model.logits(h.last)), &r.logits);
    assert!(d < 1e-4, "{name}: logits differ by {d}");

    // The same logits through the KV cache, fed in two chunks.
    let mut cache = KvCache::new();
    let a = model.forward(tokens.clone().narrow(1, 0, 10), Some(&mut cache));
    let b = model.forward(tokens.narrow(1, 10, 14), Some(&mut cache));
    let cached = values(Tensor::cat(vec![a, b], 1));
    let d = max_diff(&cached, &r.logits);
    assert!(d < 1e-4, "{name}: cached logits differ by {d}");

    let prompt: Vec<u32> = r.prompt.iter().map(|&t| t as u32).collect();
    let want: Vec<u32> = r.greedy.iter().map(|&t| t as u32).collect();
    let new = want.len() - prompt.len();
    assert_eq!(
        model.generate_greedy(&prompt, new, None, false, device),
        want,
        "{name}: greedy, no cache"
    );
    assert_eq!(
        model.generate_greedy(&prompt, new, None, true, device),
        want,
        "{name}: greedy, KV cache"
    );
}

fn parity(name: &str) {
    let device = Device::flex();
    let (cfg, model) = load_dir(&fixture(name), &device).unwrap();
    let r = reference(name);
    check(&model, &r, &device, name);
    let tmp = tempfile::tempdir().unwrap();
    save_dir(&model, &cfg, tmp.path()).unwrap();
    let (cfg2, back) = load_dir(tmp.path(), &device).unwrap();
    assert_eq!(cfg, cfg2);
    check(&back, &r, &device, &format!("{name} (saved and reloaded)"));
}

#[test]
fn llama_matches_transformers() {
    parity("llama-tiny");
}

#[test]
fn qwen2_matches_transformers() {
    parity("qwen2-tiny");
}
