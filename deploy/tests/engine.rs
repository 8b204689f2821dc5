//! The CPU engine against burn on a tiny built-in model: FP32 logits within
//! 1e-4, Int4 logits within 1e-3 of burn running the dequantized weights,
//! the same constrained decisions, and the prefix cache changing nothing.

use bevpilot_core::stage::Stage;
use burn::tensor::{Device, Int, Tensor, TensorData};
use deploy::engine::kernels::Activations;
use deploy::engine::Engine;
use quantize_gptq::checkpoint;
use quantize_gptq::gptq::GptqConfig;
use quantize_gptq::model::{quantize_model, Method};
use sft_lora::llm::CausalLm;

fn burn_logits(model: &CausalLm, ids: &[u32], device: &Device) -> Vec<f32> {
    let v: Vec<i64> = ids.iter().map(|&t| t as i64).collect();
    let t = Tensor::<2, Int>::from_data(TensorData::new(v, [1, ids.len()]), device);
    let logits = model.forward(t, None);
    let [_, n, vocab] = logits.dims();
    logits
        .narrow(1, n - 1, 1)
        .reshape([vocab])
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn engine_matches_burn_in_fp32_and_int4() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let run = bevpilot_core::RunDir::new(dir);
    let tiny = bevpilot_core::Preset::Tiny;
    dataset_gen::stage::DatasetStage::in_run(&run, tiny)
        .unwrap()
        .run(false)
        .unwrap();
    let gt = sft_lora::stage::data::Options {
        scenes: sft_lora::scenes::SceneSource::Gt,
        ..Default::default()
    };
    sft_lora::stage::data::DataStage::new(run.clone(), tiny, gt)
        .run(false)
        .unwrap();
    sft_lora::stage::base::BaseStage::in_run(&run, tiny).run(false).unwrap();
    let base = run.base();
    let train = sft_lora::stage::read_records(&run.sft_data(), sft_lora::sftdata::TRAIN).unwrap();
    let val = sft_lora::stage::read_records(&run.sft_data(), sft_lora::sftdata::VAL).unwrap();
    let device = Device::flex();
    let (llm_cfg, model, tk) = sft_lora::stage::load_model(&base, &device).unwrap();
    let prompts: Vec<Vec<u32>> = val
        .iter()
        .take(40)
        .map(|r| sft_lora::chat::prompt_ids(&tk, &r.messages[0].content, &r.messages[1].content).unwrap())
        .collect();

    let fp = Engine::load(&base).unwrap();
    assert!(!fp.int4);
    for p in prompts.iter().take(5) {
        let mut kv = fp.new_cache();
        let d = max_diff(&fp.forward(p, &mut kv), &burn_logits(&model, p, &device));
        assert!(d < 1e-4, "FP32 engine logits differ from burn by {d}");
    }

    let gcfg = GptqConfig {
        group_size: 32,
        ..GptqConfig::default()
    };
    let calib: Vec<Vec<u32>> = train
        .iter()
        .take(16)
        .map(|r| sft_lora::chat::encode(&tk, r).unwrap().input)
        .collect();
    let q = quantize_model(model, &calib, &gcfg, Method::Gptq, None, &mut |_, _| {}).unwrap();
    let gdir = dir.join("gptq");
    checkpoint::save(
        &gdir,
        &llm_cfg,
        &q.model,
        &q.linears,
        &checkpoint::quantize_config(&gcfg, q.v1, false),
        &base,
    )
    .unwrap();
    let int4 = Engine::load(&gdir).unwrap();
    assert!(int4.int4 && int4.linear_bytes() * 5 < fp.linear_bytes());
    let grammar = sft_lora::grammar::Grammar::new(&tk).unwrap();
    let mut same = 0;
    for (i, p) in prompts.iter().enumerate() {
        if i < 5 {
            let mut kv = int4.new_cache();
            let d = max_diff(&int4.forward(p, &mut kv), &burn_logits(&q.model, p, &device));
            assert!(
                d < 1e-3,
                "Int4 engine logits differ from burn's dequantized model by {d}"
            );
        }
        let (a, _) = int4.decide(p);
        let (b, _) = sft_lora::eval::decide(&q.model, &grammar, p, &device);
        same += (a == b) as usize;
    }
    assert!(
        same * 100 >= prompts.len() * 99,
        "{same} / {} decisions identical",
        prompts.len()
    );

    // W4A8: int8 inputs move the logits a little and rarely the decisions.
    let w4a8 = Engine::load_with(&gdir, Activations::Int8).unwrap();
    let (mut same, mut worst) = (0, 0.0f32);
    for (i, p) in prompts.iter().enumerate() {
        if i < 5 {
            let (mut k1, mut k2) = (int4.new_cache(), w4a8.new_cache());
            let exact = int4.forward(p, &mut k1);
            let scale = exact.iter().fold(0.0f32, |a, v| a.max(v.abs()));
            worst = worst.max(max_diff(&w4a8.forward(p, &mut k2), &exact) / scale);
        }
        same += (w4a8.decide(p).0 == int4.decide(p).0) as usize;
    }
    eprintln!(
        "W4A8: logits within {worst} of the largest, {same} / {} decisions as Int4",
        prompts.len()
    );
    assert!(
        worst < 5e-3,
        "W4A8 logits differ from the Int4 engine's by {worst} of the largest"
    );
    assert!(
        same * 100 >= prompts.len() * 95,
        "W4A8: {same} / {} decisions as Int4",
        prompts.len()
    );

    // The prefix cache gives the same answer as prefilling everything.
    let mut cold = Engine::load(&gdir).unwrap();
    cold.clear_prefix();
    for p in prompts.iter().take(5) {
        let (a, ta) = int4.decide(p);
        let (b, tb) = cold.decide(p);
        assert_eq!(a, b);
        assert!(ta.prefill_tokens < tb.prefill_tokens);
    }
}
