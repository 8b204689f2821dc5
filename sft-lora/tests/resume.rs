//! A killed SFT run resumes from its last checkpoint and ends bit-identical
//! to an uninterrupted one, LoRA dropout included. (Alone in its test binary:
//! dropout draws from burn's global generator.)

mod common;

use bevpilot_core::train::weights::export_tensors;
use bevpilot_core::train::{DeviceKind, TrainOptions};
use burn::module::Module;
use burn::tensor::Device;
use sft_lora::stage::load_model;
use sft_lora::train::{train, SftConfig};

#[test]
fn a_killed_run_resumes_bit_identically() {
    let _one = common::exclusive();
    let tmp = common::scratch("resume");
    let dir = tmp.path();
    let (train_recs, val_recs, base_dir) = common::tiny(dir);
    let device = Device::flex();
    let cfg = SftConfig {
        checkpoint_every: 2,
        ..SftConfig::preset(bevpilot_core::Preset::Tiny, 3)
    };
    assert!(cfg.lora.lora_dropout > 0.0);
    let opts = TrainOptions {
        threads: 1,
        ..TrainOptions::new(DeviceKind::Flex)
    };
    let run = |out: &str, stop: Option<usize>| {
        let (_, base, tk) = load_model(&base_dir, &device).unwrap();
        let o = TrainOptions {
            stop_after_steps: stop,
            ..opts
        };
        train(base, &tk, &train_recs, &val_recs, &cfg, &dir.join(out), &o).unwrap()
    };
    let (whole, whole_state) = run("whole", None);
    let (_, killed) = run("killed", Some(5));
    assert_eq!(killed.step, 5);
    let (resumed, resumed_state) = run("killed", None);
    // The first four steps came from the checkpoint (their timings too), not from a rerun.
    assert_eq!(resumed_state.history[..4], killed.history[..4]);
    assert_eq!(export_tensors(&whole.valid()), export_tensors(&resumed.valid()));
    let losses = |s: &sft_lora::train::SftState| s.history.iter().map(|h| h.loss).collect::<Vec<_>>();
    assert_eq!(losses(&whole_state), losses(&resumed_state));
}
