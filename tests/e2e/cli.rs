//! Command-line behaviour: bad input gives one clear error naming the field.

use crate::harness::{assert_contains_all, fails, ok, scratch};

fn with_config(name: &str, json: &str) -> String {
    let dir = scratch(name);
    let cfg = format!("{dir}/override.json");
    std::fs::write(&cfg, json).unwrap();
    let err = fails(&[
        "dataset-gen",
        "--preset",
        "tiny",
        "--config",
        &cfg,
        "--out",
        &format!("{dir}/data"),
    ]);
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1, "{err}");
    assert!(!err.contains("panicked"), "{err}");
    err
}

#[test]
fn bad_configs_name_the_field() {
    let err = with_config("bad-key", r#"{"camera": {"height": 20}}"#);
    assert!(
        err.contains("override.json") && err.contains("camera") && err.contains("unknown field `height`"),
        "{err}"
    );
    let err = with_config("bad-type", r#"{"camera": {"width_px": "wide"}}"#);
    assert!(err.contains("camera.width_px") && err.contains("invalid type"), "{err}");
    let err = with_config("bad-height", r#"{"camera": {"height_m": -20}}"#);
    assert!(err.contains("camera.height_m") && err.contains("positive"), "{err}");
    let err = with_config("bad-fov", r#"{"camera": {"fov_x_deg": 180}}"#);
    assert!(err.contains("camera.fov_x_deg") && err.contains("(0, 180)"), "{err}");
    let err = with_config("bad-json", r#"{"camera": "#);
    assert!(err.contains("override.json"), "{err}");
}

#[test]
fn bad_flags_are_rejected() {
    let err = fails(&["dataset-gen", "--preset", "huge"]);
    assert!(err.contains("huge") && err.contains("tiny, quick, paper"), "{err}");
    let err = fails(&["dataset-gen", "--preset", "tiny", "--shard", "2/2"]);
    assert!(err.contains("0 <= i < n"), "{err}");
    let err = fails(&["dataset-gen", "--preset", "tiny", "--scenario", "parking"]);
    assert!(err.contains("parking"), "{err}");
    let err = fails(&["dataset-gen", "verify", &scratch("empty")]);
    assert!(err.contains("manifest.json"), "{err}");
}

#[test]
fn bench_sim_prints_a_table() {
    let out = ok(&["bench", "sim", "--secs", "0.05", "--expert-episodes", "3"]);
    assert_contains_all(
        &out,
        &[
            "steps/s",
            "rendered frames 128x128",
            "PNG-encoded",
            "expert failure rate, car_following",
        ],
    );
}

const STAGES: [&str; 8] = [
    "dataset-gen",
    "train-bev",
    "sft-lora data",
    "sft-lora base",
    "sft-lora train",
    "quantize-gptq",
    "deploy package",
    "deploy eval",
];

/// The stages of the tiny preset's one DAgger round, after those (in `dagger/1`).
const ROUND: [&str; 5] = [
    "deploy dagger",
    "sft-lora train",
    "quantize-gptq",
    "deploy package",
    "deploy eval",
];

/// What each stage after the detector writes, to see that it changed.
const DOWNSTREAM: [(&str, &str); 6] = [
    ("sft-lora data", "sft/data/train.jsonl"),
    ("sft-lora base", "base/model.safetensors"),
    ("sft-lora train", "sft/merged/model.safetensors"),
    ("quantize-gptq", "gptq/model.safetensors"),
    ("deploy package", "agent/detector/detector.safetensors"),
    ("deploy eval", "eval/eval.json"),
];

#[test]
fn pipeline_reruns_exactly_the_stages_whose_inputs_changed() {
    let run = scratch("pipeline");
    let pipeline = || ok(&["pipeline", "--preset", "tiny", "--run", &run]);
    let first = pipeline();
    for s in STAGES {
        assert!(first.contains(&format!("{s}: runs into")), "{s} did not run\n{first}");
    }
    for s in ROUND {
        assert!(
            first.contains(&format!("{s}: runs into {run}/dagger/1/")),
            "{s} of the DAgger round did not run\n{first}"
        );
    }
    assert!(first.contains("maneuver accuracy"), "{first}");
    let read = |rel: &str| std::fs::read(format!("{run}/{rel}")).unwrap();
    let before: Vec<Vec<u8>> = DOWNSTREAM.iter().map(|(_, f)| read(f)).collect();

    // Another detector: everything after it reruns and writes something new.
    ok(&["train-bev", "--preset", "tiny", "--run", &run, "--seed", "7", "--fresh"]);
    let second = pipeline();
    for s in ["dataset-gen", "train-bev"] {
        assert!(
            second.contains(&format!("{s}: {run}")) && !second.contains(&format!("{s}: runs")),
            "{second}"
        );
    }
    for ((s, file), old) in DOWNSTREAM.iter().zip(&before) {
        assert!(second.contains(&format!("{s}: runs into")), "{s} was skipped\n{second}");
        assert_ne!(&read(file), old, "{s}: {file} did not change");
    }
    assert!(
        second.contains("sft-lora data: runs into") && second.contains("input changed: detector"),
        "{second}"
    );

    // Nothing changed: every stage is skipped.
    let third = pipeline();
    assert_eq!(
        third.matches("is complete, skipped").count(),
        STAGES.len() + ROUND.len(),
        "{third}"
    );
    assert!(!third.contains("runs into"), "{third}");
}
