//! `bevpilot train-bev` end to end on the tiny preset: the stage, its outputs,
//! eval, export, bench and bad input.

use crate::harness::{assert_contains_all, fails, ok, scratch};

fn trained_run(name: &str) -> String {
    let run = scratch(name);
    ok(&["dataset-gen", "--preset", "tiny", "--run", &run]);
    let out = ok(&["train-bev", "--preset", "tiny", "--run", &run]);
    assert!(out.contains("recall") && out.contains("density low"), "{out}");
    run
}

#[test]
fn stage_writes_every_output_and_skips_when_complete() {
    let run = trained_run("bev-stage");
    let bev = format!("{run}/bev");
    for f in [
        "config.json",
        "metrics.json",
        "detector.safetensors",
        "detector.json",
        "loss.png",
        "detections_low.png",
        "detections_medium.png",
        "detections_high.png",
        "checkpoint/state.json",
        "heldout/manifest.json",
    ] {
        assert!(std::path::Path::new(&bev).join(f).exists(), "missing {f}");
    }
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{bev}/metrics.json")).unwrap()).unwrap();
    for k in ["recall", "precision", "position_error_m", "size_error_m"] {
        assert!(m[k].is_number(), "metrics.json lacks {k}: {m}");
    }
    assert!(m["by_density"]["low"]["frames"].as_u64().unwrap() > 0, "{m}");
    assert!(m["training"]["epochs"].as_u64().unwrap() >= 1, "{m}");
    let again = ok(&["train-bev", "--preset", "tiny", "--run", &run]);
    assert!(again.contains("is complete, skipped"), "{again}");

    // eval on the held-out split writes metrics where asked and prints the table.
    let out_dir = scratch("bev-eval");
    let table = ok(&[
        "train-bev",
        "eval",
        "--data",
        &format!("{bev}/heldout"),
        "--model",
        &bev,
        "--out",
        &out_dir,
    ]);
    assert!(table.contains("weather") && table.contains("recall"), "{table}");
    let e: serde_json::Value =
        serde_json::from_slice(&std::fs::read(format!("{out_dir}/metrics.json")).unwrap()).unwrap();
    assert_eq!(
        e["recall"], m["recall"],
        "eval of the same frames gives the stage's numbers"
    );

    // export: PyTorch names and layouts, BatchNorm statistics, config metadata.
    let file = format!("{out_dir}/detector.safetensors");
    ok(&["train-bev", "export", "--model", &bev, "--out", &file]);
    let bytes = std::fs::read(&file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let names = st.names();
    for n in [
        "backbone.conv1.weight",
        "backbone.bn1.weight",
        "backbone.bn1.running_mean",
        "backbone.bn1.running_var",
        "backbone.layers.0.blocks.0.conv1.weight",
        "encoder.0.self_attn.query.weight",
        "class_head.linear2.weight",
        "pos_embed",
    ] {
        assert!(names.contains(&n), "export lacks {n}: {names:?}");
    }
    let cfg: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{bev}/config.json")).unwrap()).unwrap();
    let d = cfg["model"]["d_model"].as_u64().unwrap() as usize;
    let w = st.tensor("class_head.linear2.weight").unwrap();
    assert_eq!(w.shape(), &[1, d], "Linear weights are stored [out, in]");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    assert!(meta.metadata().as_ref().unwrap()["config"].contains("d_model"));
}

#[test]
fn bench_bev_prints_latency_and_throughput() {
    let out = ok(&["bench", "bev", "--preset", "tiny", "--iters", "5", "--steps", "1"]);
    assert_contains_all(
        &out,
        &[
            "detector latency p50",
            "detector latency p99",
            "training, batch 8 (flex, 1 thread)",
            "(ndarray, 1 thread)",
            "flex / ndarray",
        ],
    );
}

#[test]
fn missing_data_and_bad_config_are_clear_errors() {
    let run = scratch("bev-nodata");
    let err = fails(&["train-bev", "--preset", "tiny", "--run", &run]);
    assert!(err.contains("manifest.json") && err.contains("dataset-gen"), "{err}");

    ok(&["dataset-gen", "--preset", "tiny", "--run", &run]);
    let cfg = format!("{run}/bad.json");
    std::fs::write(&cfg, r#"{"model": {"d_model": "wide"}}"#).unwrap();
    let err = fails(&["train-bev", "--preset", "tiny", "--run", &run, "--config", &cfg]);
    assert!(err.contains("bad.json") && err.contains("model"), "{err}");

    let err = fails(&["train-bev", "--preset", "tiny", "--run", &run, "--resume"]);
    assert!(err.contains("no checkpoint"), "{err}");
}
