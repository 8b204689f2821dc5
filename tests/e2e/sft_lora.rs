//! `bevpilot sft-lora data` end to end on the tiny preset.

use crate::harness::{fails, ok, scratch};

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
    let space = sft_lora::control::ControlSpace::default();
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
        assert!(m[1]["content"].as_str().unwrap().starts_with("scene v1\ntask: "));
        space.parse(m[2]["content"].as_str().unwrap()).unwrap();
    }

    ok(&["train-bev", "--preset", "tiny", "--run", &run]);
    ok(&["sft-lora", "data", "--preset", "tiny", "--run", &run]);
    let det = records(&format!("{run}/sft/data/train.jsonl"));
    assert_eq!(det.len(), train.len());
    assert!(det.iter().all(|r| r["source"] == "detector"));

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
