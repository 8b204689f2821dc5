//! LoRA SFT on the tiny preset: only the adapters and the control-token rows
//! move, the loss falls, and the outputs are PEFT / HF files that load back.

mod common;

use bevpilot_core::train::weights::export_tensors;
use bevpilot_core::train::{DeviceKind, TrainOptions};
use burn::module::Module;
use burn::tensor::Device;
use sft_lora::llm::load_dir;
use sft_lora::lora::is_trainable;
use sft_lora::stage::load_model;
use sft_lora::train::{train, SftConfig};

fn options() -> TrainOptions {
    TrainOptions {
        threads: 1,
        ..TrainOptions::new(DeviceKind::Flex)
    }
}

#[test]
fn training_moves_only_the_adapters_and_lowers_the_loss() {
    let _one = common::exclusive();
    let tmp = common::scratch("train");
    let dir = tmp.path();
    let (train_recs, val_recs, base_dir) = common::tiny(dir);
    let device = Device::flex();
    let (_, base, tk) = load_model(&base_dir, &device).unwrap();
    let before = export_tensors(&base);
    let mut cfg = SftConfig {
        epochs: 8,
        ..SftConfig::preset(bevpilot_core::Preset::Tiny, 0)
    };
    cfg.optim.lr = 1e-2;
    let (model, state) = train(base, &tk, &train_recs, &val_recs, &cfg, &dir.join("sft"), &options()).unwrap();
    assert_eq!(state.step, state.total_steps);
    let after = export_tensors(&model.valid());
    let mut trained = 0;
    for (name, t) in &after {
        match before.get(name) {
            Some(b) => assert_eq!(b, t, "frozen tensor {name} changed"),
            None => {
                assert!(is_trainable(name), "unexpected tensor {name}");
                trained += t.values.iter().any(|&v| v != 0.0) as usize;
            }
        }
    }
    // Every LoRA B and both token deltas started at zero; A and B moved.
    assert!(trained > 0 && after.keys().any(|n| n.contains("token_adapter")));
    let h = &state.history;
    let mean = |s: &[sft_lora::train::StepStats]| s.iter().map(|x| x.loss).sum::<f64>() / s.len() as f64;
    // By at least a third: the first answer token, the speed bin, stays
    // hard for a model this small on 48 records (7.91 -> 4.77 here).
    assert!(
        mean(&h[h.len() - 4..]) < 0.65 * mean(&h[..4]),
        "loss {} -> {}",
        mean(&h[..4]),
        mean(&h[h.len() - 4..])
    );
    assert_eq!(state.val.len(), cfg.epochs);
    for v in &state.val {
        assert!(v.speed_gain.is_finite() && v.speed_mae_mps > 0.0, "{v:?}");
    }
}

#[test]
fn merged_model_equals_the_adapted_model() {
    let _one = common::exclusive();
    let tmp = common::scratch("merge");
    let dir = tmp.path();
    let (train_recs, val_recs, base_dir) = common::tiny(dir);
    let device = Device::flex();
    let (llm_cfg, base, tk) = load_model(&base_dir, &device).unwrap();
    let cfg = SftConfig::preset(bevpilot_core::Preset::Tiny, 0);
    let (model, _) = train(base, &tk, &train_recs, &val_recs, &cfg, &dir.join("sft"), &options()).unwrap();
    let model = model.valid();
    let ids: Vec<i64> = sft_lora::chat::encode(&tk, &val_recs[0])
        .unwrap()
        .input
        .iter()
        .map(|&t| t as i64)
        .collect();
    let n = ids.len();
    let tokens =
        burn::tensor::Tensor::<2, burn::tensor::Int>::from_data(burn::tensor::TensorData::new(ids, [1, n]), &device);
    let values = |t: burn::tensor::Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
    let want = values(model.forward(tokens.clone(), None));
    // Saved and loaded back as a plain HF directory.
    let out = dir.join("merged");
    sft_lora::llm::save_dir(&model.merged(), &llm_cfg, &out).unwrap();
    let (_, merged) = load_dir(&out, &device).unwrap();
    let got = values(merged.forward(tokens, None));
    let d = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(d < 1e-4, "merged logits differ by {d}");
}

/// The mean over `recs` of the expected speed change (the speed bins'
/// softmax-weighted value at the speed token) and of the expert's [m/s].
fn mean_speed_changes(
    model: &sft_lora::llm::CausalLm,
    tk: &sft_lora::tokenizer::TextTokenizer,
    recs: &[sft_lora::sftdata::SftRecord],
) -> (f64, f64) {
    use sft_lora::sft::{batch, speed_readout, SpeedBins};
    let device = Device::flex();
    let items: Vec<_> = recs.iter().map(|r| sft_lora::chat::encode(tk, r).unwrap()).collect();
    let b = batch(&items, tk.id(sft_lora::tokenizer::PAD), &device);
    let changes = speed_readout(
        &model.forward_at(b.input.clone(), b.rows.clone()),
        &b,
        &SpeedBins::new(tk),
    );
    assert_eq!(changes.len(), recs.len());
    let mean = |f: fn(&(f64, f64)) -> f64| changes.iter().map(f).sum::<f64>() / recs.len() as f64;
    (mean(|c| c.0), mean(|c| c.1))
}

/// A model this small answers nearly the same distribution for every
/// record; the term moves its expectation towards the expert's mean.
#[test]
fn the_speed_mean_term_pulls_the_expected_speed_change_to_the_expert_s() {
    let _one = common::exclusive();
    let tmp = common::scratch("mean");
    let dir = tmp.path();
    let (train_recs, val_recs, base_dir) = common::tiny(dir);
    let device = Device::flex();
    let fit = |weight: f64, out: &str| {
        let (_, base, tk) = load_model(&base_dir, &device).unwrap();
        let mut cfg = SftConfig {
            speed_mean_weight: weight,
            epochs: 8,
            ..SftConfig::preset(bevpilot_core::Preset::Tiny, 0)
        };
        cfg.optim.lr = 1e-2;
        let (model, _) = train(base, &tk, &train_recs, &val_recs, &cfg, &dir.join(out), &options()).unwrap();
        let (model_mean, expert_mean) = mean_speed_changes(&model.valid(), &tk, &train_recs[..cfg.max_records]);
        (model_mean - expert_mean).abs()
    };
    // Weight 30: on prompt v7's tiny records 10 closed only 40 % of the
    // gap in 8 epochs (0.251 -> 0.151 m/s), 30 closes 80 %.
    let (plain, mean) = (fit(0.0, "plain"), fit(30.0, "mean"));
    eprintln!("mean speed change missed by {plain:.3} m/s without the term, {mean:.3} with it");
    assert!(
        mean < 0.5 * plain,
        "the expected speed change misses the expert's mean by {plain:.3} m/s without the term, {mean:.3} with it"
    );
}

/// The base model is pretrained on the logged drives alone: with
/// counterfactuals in the records or without, it is the same model, byte
/// for byte, so a run with them fine-tunes the base a run without has.
#[test]
fn the_base_model_is_the_same_with_counterfactuals_or_without() {
    use bevpilot_core::stage::Stage;
    use bevpilot_core::{Preset, RunDir};
    use sft_lora::stage::{base, data, read_records};

    let _one = common::exclusive();
    let dir = common::scratch("base-closing");
    let run = RunDir::new(dir.path());
    dataset_gen::stage::DatasetStage::in_run(&run, Preset::Tiny)
        .unwrap()
        .run(false)
        .unwrap();
    let mut models = Vec::new();
    for (name, share) in [("without", 0.0), ("with", 0.5)] {
        let records = dir.path().join(format!("data_{name}"));
        let opts = data::Options {
            scenes: sft_lora::scenes::SceneSource::Gt,
            out: Some(records.clone()),
            closing_share: share,
            closing_side_share: share,
            cleared_share: share,
            threshold_share: share,
            passing_share: share,
            speed_share: share,
            ..Default::default()
        };
        data::DataStage::new(run.clone(), Preset::Tiny, opts)
            .run(false)
            .unwrap();
        let made = read_records(&records, sft_lora::sftdata::TRAIN).unwrap();
        assert_eq!(made.iter().any(|r| r.counterfactual), share > 0.0, "{name}");
        let out = dir.path().join(format!("base_{name}"));
        let opts = base::Options {
            seed: None,
            data: Some(records),
            out: Some(out.clone()),
        };
        base::BaseStage::new(run.clone(), Preset::Tiny, opts)
            .run(false)
            .unwrap();
        models.push(std::fs::read(out.join("model.safetensors")).unwrap());
    }
    assert!(models[0] == models[1], "the base depends on the counterfactuals");
}

#[test]
fn the_step_bench_times_the_same_batches_both_ways() {
    use sft_lora::bench::{train_steps, Head};
    let _one = common::exclusive();
    let tmp = common::scratch("bench");
    let (train_recs, _, base_dir) = common::tiny(tmp.path());
    let device = Device::flex();
    let (_, base, tk) = load_model(&base_dir, &device).unwrap();
    let cfg = SftConfig::preset(bevpilot_core::Preset::Tiny, 0);
    let [every, scored] = train_steps(base.clone(), &tk, &train_recs, &cfg, 2, &device).unwrap();
    assert_eq!((every.head, scored.head), (Head::Everywhere, Head::Scored));
    assert_eq!((every.steps, scored.steps), (2, 2));
    assert!(every.tokens > 0 && every.tokens == scored.tokens);
    assert!(every.seconds > 0.0 && scored.seconds > 0.0);
    // More steps than the records make batches: an error that says so.
    let err = train_steps(base, &tk, &train_recs, &cfg, train_recs.len(), &device).unwrap_err();
    assert!(err.to_string().contains("fewer than"), "{err}");
}
