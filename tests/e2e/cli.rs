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
    assert!(err.contains("unknown preset `huge`"), "{err}");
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

#[test]
fn pipeline_runs_the_existing_stages_and_skips_finished_ones() {
    let run = scratch("pipeline");
    let first = ok(&["pipeline", "--preset", "tiny", "--run", &run]);
    assert!(
        first.contains(&format!("{run}/data")) && first.contains("verify"),
        "{first}"
    );
    assert!(
        first.contains("train-bev:") && first.contains(&format!("{run}/bev")),
        "{first}"
    );
    let second = ok(&["pipeline", "--preset", "tiny", "--run", &run]);
    assert!(second.contains("verify"), "{second}");
    for stage in [
        "train-bev",
        "sft-lora data",
        "sft-lora base",
        "sft-lora train",
        "quantize-gptq",
    ] {
        assert!(
            second.contains(&format!("{stage}: ")) && second.matches("is complete, skipped").count() == 5,
            "{second}"
        );
    }
    assert!(second.contains("maneuver accuracy"), "{second}");
}
