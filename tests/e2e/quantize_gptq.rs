//! `bevpilot quantize-gptq` end to end: the layer mode on the reference
//! fixture, and the whole stage on the tiny preset.

use crate::harness::{assert_contains_all, fails, ok, scratch};

fn fixture() -> String {
    format!(
        "{}/quantize-gptq/tests/fixtures/layer.safetensors",
        env!("CARGO_MANIFEST_DIR")
    )
}

#[test]
fn layer_mode_reproduces_the_reference_error() {
    let dir = scratch("gptq-layer");
    let out = format!("{dir}/out.safetensors");
    let s = ok(&[
        "quantize-gptq",
        "layer",
        "--input",
        &fixture(),
        "--out",
        &out,
        "--seq-len",
        "64",
    ]);
    // The reference's asym_g128 error is 8716 (RTN 16511).
    assert_contains_all(
        &s,
        &["[192 x 384]", "3 groups", "output squared error 8716.", "RTN 16511."],
    );
    let bytes = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for name in [
        "dequantized",
        "codes",
        "scale",
        "zero",
        "g_idx",
        "output_sq_error",
        "packed.qweight",
    ] {
        assert!(st.tensor(name).is_ok(), "missing {name}");
    }
    let err = fails(&[
        "quantize-gptq",
        "layer",
        "--input",
        &fixture(),
        "--out",
        &out,
        "--group-size",
        "100",
    ]);
    assert!(err.contains("group_size 100") && err.contains("384"), "{err}");
    let err = fails(&[
        "quantize-gptq",
        "layer",
        "--input",
        &format!("{dir}/none.safetensors"),
        "--out",
        &out,
    ]);
    assert!(err.contains("none.safetensors"), "{err}");
}

#[test]
fn quantize_stage_writes_a_gptq_checkpoint_and_compares_with_rtn() {
    let run = scratch("gptq-stage");
    let err = fails(&["quantize-gptq", "--preset", "tiny", "--run", &run]);
    assert!(err.contains("sft-lora train"), "{err}");
    ok(&["dataset-gen", "--preset", "tiny", "--run", &run]);
    ok(&["sft-lora", "data", "--preset", "tiny", "--run", &run, "--scenes", "gt"]);
    ok(&["sft-lora", "base", "--preset", "tiny", "--run", &run]);
    ok(&["sft-lora", "train", "--preset", "tiny", "--run", &run]);
    let out = ok(&["quantize-gptq", "--preset", "tiny", "--run", &run]);
    assert_contains_all(&out, &["GPTQ 4b", "RTN 4b", "bits/weight", "format gptq"]);
    for f in [
        "config.json",
        "quantize_config.json",
        "model.safetensors",
        "tokenizer.json",
        "metrics.json",
    ] {
        assert!(std::path::Path::new(&format!("{run}/gptq/{f}")).exists(), "missing {f}");
    }
    assert!(!std::path::Path::new(&format!("{run}/gptq/partial")).exists());
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(format!("{run}/gptq/metrics.json")).unwrap()).unwrap();
    for key in ["fp32", "gptq", "rtn"] {
        assert!(m["perplexity"][key].as_f64().unwrap() > 1.0, "{m}");
    }
    assert!(m["bits_per_weight"].as_f64().unwrap() < 8.0 && m["weight_bytes"]["int4"].as_u64().unwrap() > 0);
    let again = ok(&["quantize-gptq", "--preset", "tiny", "--run", &run]);
    assert!(again.contains("is complete, skipped"), "{again}");
    let e = ok(&[
        "quantize-gptq",
        "eval",
        "--model",
        &format!("{run}/gptq"),
        "--fp32",
        &format!("{run}/sft/merged"),
        "--data",
        &format!("{run}/sft/data"),
    ]);
    assert!(
        e.contains("answer perplexity: FP32") && e.contains("agreement with FP32"),
        "{e}"
    );
}
