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
