//! `bevpilot sft-lora data` end to end on the tiny preset.

use crate::harness::{assert_contains_all, fails, ok, scratch};

fn records(path: &str) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn sft_data_from_detector_and_from_ground_truth() {
    let run = scratch("sft-data");
    ok(&["dataset-gen", "--preset", "tiny", "--run", &run]);
    let err = fails(&["sft-lora", "data", "--preset", "tiny", "--run", &run]);
    assert!(err.contains("--scenes gt"), "{err}");

    let out = ok(&["sft-lora", "data", "--preset", "tiny", "--run", &run, "--scenes", "gt"]);
    assert!(out.contains("train") && out.contains("val"), "{out}");
    let space = sft_lora::control::ControlSpec::default();
    let train = records(&format!("{run}/sft/data/train.jsonl"));
    let val = records(&format!("{run}/sft/data/val.jsonl"));
    assert!(!train.is_empty() && !val.is_empty());
    let train_eps: std::collections::BTreeSet<u64> = train.iter().map(|r| r["episode"].as_u64().unwrap()).collect();
    assert!(
        val.iter().all(|r| !train_eps.contains(&r["episode"].as_u64().unwrap())),
        "split by episode"
    );
    for r in train.iter().chain(&val) {
        let m = r["messages"].as_array().unwrap();
        assert_eq!(
            m.iter().map(|x| x["role"].as_str().unwrap()).collect::<Vec<_>>(),
            ["system", "user", "assistant"]
        );
        assert!(m[1]["content"].as_str().unwrap().starts_with("scene v8\ntask: "));
        space.parse(m[2]["content"].as_str().unwrap()).unwrap();
    }

    ok(&["train-bev", "--preset", "tiny", "--run", &run]);
    ok(&["sft-lora", "data", "--preset", "tiny", "--run", &run]);
    let det = records(&format!("{run}/sft/data/train.jsonl"));
    // The same logged decisions; the closing counterfactuals follow the
    // tracked leads each source sees.
    let logged = |v: &[serde_json::Value]| v.iter().filter(|r| r["counterfactual"] != true).count();
    assert_eq!(logged(&det), logged(&train));
    assert!(train.len() > logged(&train), "the tiny drives close on leads");
    assert!(det.iter().all(|r| r["source"] == "detector"));
    // The binary runs the detector on deploy's engine, and the stage says so.
    let stage: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{run}/sft/data/stage.json")).unwrap()).unwrap();
    assert_eq!(stage["config"]["detector"], "engine", "{stage}");

    ok(&[
        "sft-lora",
        "data",
        "--preset",
        "tiny",
        "--run",
        &run,
        "--scenes",
        "gt",
        "--input",
        "simplified",
    ]);
    let simple = records(&format!("{run}/sft/data_simplified/train.jsonl"));
    assert!(simple[0]["messages"][1]["content"].as_str().unwrap().contains("lead: "));
}

#[test]
fn base_model_is_an_hf_directory_that_loads_back() {
    let run = scratch("sft-base");
    let err = fails(&["sft-lora", "base", "--preset", "tiny", "--run", &run]);
    assert!(err.contains("sft-lora data"), "{err}");
    ok(&["dataset-gen", "--preset", "tiny", "--run", &run]);
    ok(&["sft-lora", "data", "--preset", "tiny", "--run", &run, "--scenes", "gt"]);
    let out = ok(&["sft-lora", "base", "--preset", "tiny", "--run", &run]);
    assert!(out.contains("parameters") && out.contains("perplexity"), "{out}");
    let dir = std::path::PathBuf::from(format!("{run}/base"));
    let device = train_bev::burn::tensor::Device::flex();
    let (cfg, model) = sft_lora::llm::load_dir(&dir, &device).unwrap();
    let tk = sft_lora::tokenizer::TextTokenizer::load(&dir.join("tokenizer.json"), &Default::default()).unwrap();
    assert_eq!(cfg.vocab_size, tk.vocab_size());
    let prompt = tk.encode("scene v1\ntask: follow\n").unwrap();
    let out = model.generate_greedy(&prompt, 4, None, true, &device);
    assert_eq!(out.len(), prompt.len() + 4);
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    assert!(
        m["perplexity"].as_f64().unwrap() > 1.0 && m["tokens_seen"].as_u64().unwrap() > 0,
        "{m}"
    );
}

#[test]
fn sft_train_writes_peft_adapter_merged_model_and_metrics() {
    let run = scratch("sft-train");
    let err = fails(&["sft-lora", "train", "--preset", "tiny", "--run", &run]);
    assert!(err.contains("base") && err.contains("bevpilot sft-lora base"), "{err}");
    assert!(!err.contains("download") && !err.contains("hub"), "{err}");
    ok(&["dataset-gen", "--preset", "tiny", "--run", &run]);
    ok(&["sft-lora", "data", "--preset", "tiny", "--run", &run, "--scenes", "gt"]);
    ok(&["sft-lora", "base", "--preset", "tiny", "--run", &run]);
    let out = ok(&["sft-lora", "train", "--preset", "tiny", "--run", &run]);
    assert_contains_all(
        &out,
        &[
            "trainable of",
            "tokens/s",
            "maneuver accuracy",
            "target-speed MAE",
            "decision latency",
        ],
    );
    let sft = std::path::PathBuf::from(format!("{run}/sft"));
    for f in [
        "adapter/adapter_model.safetensors",
        "adapter/adapter_config.json",
        "merged/config.json",
        "merged/model.safetensors",
        "merged/tokenizer.json",
        "train.json",
        "history.json",
        "loss.png",
        "metrics.json",
        "answers.jsonl",
    ] {
        assert!(sft.join(f).exists(), "missing {f}");
    }
    let bytes = std::fs::read(sft.join("adapter/adapter_model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let a = st
        .tensor("base_model.model.model.layers.0.self_attn.q_proj.lora_A.weight")
        .unwrap();
    let b = st
        .tensor("base_model.model.model.layers.0.mlp.down_proj.lora_B.weight")
        .unwrap();
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sft.join("adapter/adapter_config.json")).unwrap()).unwrap();
    let r = cfg["r"].as_u64().unwrap() as usize;
    assert_eq!(a.shape()[0], r); // A [r, in]
    assert_eq!(b.shape()[1], r); // B [out, r]
    assert_eq!(cfg["peft_type"], "LORA");
    assert!(st
        .tensor("base_model.model.model.embed_tokens.token_adapter.trainable_tokens_delta")
        .is_ok());
    assert_eq!(
        cfg["trainable_token_indices"]["embed_tokens"].as_array().unwrap().len(),
        sft_lora::control::ControlSpec::default().special_tokens().len()
    );
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(sft.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["unparsed"], 0, "{m}");
    assert!(m["maneuver_accuracy"].as_f64().is_some() && m["training"]["steps"].as_u64().unwrap() > 0);
    // Finished outputs are not trained again; eval reads the merged directory.
    let again = ok(&["sft-lora", "train", "--preset", "tiny", "--run", &run]);
    assert!(again.contains("is complete, skipped"), "{again}");
    let merged = format!("{run}/sft/merged");
    let eval = ok(&[
        "sft-lora",
        "eval",
        "--model",
        &merged,
        "--data",
        &format!("{run}/sft/data"),
    ]);
    assert!(eval.contains("maneuver accuracy"), "{eval}");
    let e: serde_json::Value =
        serde_json::from_slice(&std::fs::read(format!("{merged}/metrics.json")).unwrap()).unwrap();
    assert_eq!(e["maneuver_accuracy"], m["maneuver_accuracy"]);
    // One answer a validation record, in the split's order, beside each metrics.json.
    let val = records(&format!("{run}/sft/data/val.jsonl"));
    for answers in [
        records(&format!("{run}/sft/answers.jsonl")),
        records(&format!("{merged}/answers.jsonl")),
    ] {
        assert_eq!(answers.len(), val.len());
        for (a, r) in answers.iter().zip(&val) {
            assert_eq!((&a["episode"], &a["step"]), (&r["episode"], &r["step"]));
            assert_eq!(a["prompt"], r["messages"][1]["content"]);
            assert_eq!(a["expert"], r["control"]["maneuver"]);
        }
        let unparsed = answers.iter().filter(|a| a["answered"].is_null()).count();
        assert_eq!(unparsed as u64, m["unparsed"].as_u64().unwrap());
        let right = answers.iter().filter(|a| a["answered"] == a["expert"]).count();
        let acc = m["maneuver_accuracy"].as_f64().unwrap();
        assert!(
            (right as f64 / val.len() as f64 - acc).abs() < 1e-9,
            "{right} right, accuracy {acc}"
        );
    }
    let bad = fails(&[
        "sft-lora",
        "train",
        "--preset",
        "tiny",
        "--run",
        &run,
        "--base",
        "no/such/base/dir",
        "--fresh",
    ]);
    assert!(
        bad.contains("no/such/base/dir") && bad.contains("no such directory"),
        "{bad}"
    );
    let tokens = ok(&["sft-lora", "tokens", "--preset", "tiny", "--run", &run]);
    assert!(
        tokens.contains("prompt tokens") && tokens.contains("sft/data"),
        "{tokens}"
    );

    // One NaN weight: every loader refuses the model, naming the tensor.
    let broken = scratch("sft-nan");
    for f in ["config.json", "tokenizer.json", "control.json"] {
        std::fs::copy(format!("{merged}/{f}"), format!("{broken}/{f}")).unwrap();
    }
    let bytes = std::fs::read(format!("{merged}/model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let name = "model.layers.0.mlp.up_proj.weight";
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let t = tensors.iter_mut().find(|t| t.0 == name).unwrap();
    t.2[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap(),
            )
        })
        .collect();
    std::fs::write(
        format!("{broken}/model.safetensors"),
        safetensors::serialize(views, None).unwrap(),
    )
    .unwrap();
    let data = format!("{run}/sft/data");
    let err = fails(&["sft-lora", "eval", "--model", &broken, "--data", &data]);
    assert!(
        err.contains(name) && err.contains("NaN") && err.contains("not finite"),
        "{err}"
    );

    // The maneuver logit adjustment: a changed configuration trains again,
    // and the merged model's spec carries -tau ln(share) relative to the
    // most frequent maneuver of an epoch; the records' spec carries none.
    let adj = format!("{run}/adjust.json");
    std::fs::write(&adj, r#"{"maneuver_adjust_tau": 1.0}"#).unwrap();
    let out = ok(&["sft-lora", "train", "--preset", "tiny", "--run", &run, "--config", &adj]);
    assert!(out.contains("macro, +-0.3 s of timing"), "{out}");
    let spec = |dir: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(format!("{dir}/control.json")).unwrap()).unwrap()
    };
    assert!(spec(&data).get("maneuver_bias").is_none());
    let bias = spec(&merged)["maneuver_bias"].clone();
    let values: Vec<f64> = ["keep_lane", "follow", "change_left", "change_right", "brake"]
        .iter()
        .map(|m| bias[m].as_f64().unwrap_or_else(|| panic!("no bias for {m}: {bias}")))
        .collect();
    assert!(values.iter().all(|&v| v.is_finite() && v >= 0.0), "{bias}");
    assert!(values.contains(&0.0) && values.iter().any(|&v| v > 0.0), "{bias}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(format!("{run}/sft/metrics.json")).unwrap()).unwrap();
    let e = ok(&["sft-lora", "eval", "--model", &merged, "--data", &data]);
    assert!(e.contains("macro maneuver accuracy"), "{e}");
    let again: serde_json::Value =
        serde_json::from_slice(&std::fs::read(format!("{merged}/metrics.json")).unwrap()).unwrap();
    assert_eq!(again["macro_maneuver_accuracy"], m["macro_maneuver_accuracy"]);
}
