//! dataset-gen end to end: determinism, shards, regeneration, resume, verify.

use crate::harness::{assert_same_tree, fails, ok, scratch, tree};

const TINY: &[&str] = &["dataset-gen", "--preset", "tiny", "--out"];

fn gen(out: &str, extra: &[&str]) -> String {
    let mut args = TINY.to_vec();
    args.push(out);
    args.extend_from_slice(extra);
    ok(&args)
}

#[test]
fn same_seed_gives_identical_bytes_and_verify_passes() {
    let (a, b) = (scratch("det-a"), scratch("det-b"));
    gen(&a, &["--seed", "5"]);
    gen(&b, &["--seed", "5"]);
    assert_same_tree(&a, &b);
    let files = tree(&a);
    assert!(files.iter().any(|(n, _)| n == "labels.jsonl"));
    assert!(files
        .iter()
        .any(|(n, _)| n.starts_with("frames/") && n.ends_with(".png")));
    assert!(files.iter().any(|(n, _)| n.starts_with("logs/frames/")));
    assert!(ok(&["dataset-gen", "verify", &a]).contains("ok"));
    let c = scratch("det-c");
    gen(&c, &["--seed", "6"]);
    let labels = |d: &str| std::fs::read(format!("{d}/labels.jsonl")).unwrap();
    assert_ne!(labels(&a), labels(&c), "another seed must give another dataset");
}

#[test]
fn merged_shards_equal_the_unsharded_dataset() {
    let (whole, s0, s1, merged) = (
        scratch("sh-whole"),
        scratch("sh-0"),
        scratch("sh-1"),
        scratch("sh-merged"),
    );
    gen(&whole, &["--frames", "30"]);
    gen(&s0, &["--frames", "30", "--shard", "0/2"]);
    gen(&s1, &["--frames", "30", "--shard", "1/2"]);
    let frames = |d: &str| tree(d).into_iter().filter(|(n, _)| n.starts_with("frames/")).count();
    assert_eq!(frames(&s0) + frames(&s1), frames(&whole));
    ok(&["dataset-gen", "merge", &s0, &s1, "--out", &merged]);
    assert_same_tree(&whole, &merged);
    let err = fails(&["dataset-gen", "merge", &s0, "--out", &scratch("sh-bad")]);
    assert!(err.contains("shard 1/2 is missing"), "{err}");
}

#[test]
fn regenerate_rebuilds_from_the_manifest_alone() {
    let (a, b) = (scratch("regen-a"), scratch("regen-b"));
    gen(&a, &["--seed", "11", "--weather", "rain", "--filter-mode", "clip"]);
    // Only the manifest travels.
    let only = scratch("regen-manifest");
    std::fs::copy(format!("{a}/manifest.json"), format!("{only}/manifest.json")).unwrap();
    ok(&["dataset-gen", "regenerate", &only, "--out", &b]);
    assert_same_tree(&a, &b);
}

#[test]
fn a_killed_run_resumes_to_the_same_dataset() {
    let (clean, killed) = (scratch("resume-clean"), scratch("resume-killed"));
    gen(&clean, &["--frames", "480"]);
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_bevpilot"))
        .args(["dataset-gen", "--preset", "tiny", "--frames", "480", "--out", &killed])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    let _ = child.kill();
    let _ = child.wait();
    gen(&killed, &["--frames", "480"]);
    assert_same_tree(&clean, &killed);
    assert!(ok(&["dataset-gen", "verify", &killed]).contains("ok"));
    // Resuming with other settings is refused rather than mixing datasets.
    let err = fails(&["dataset-gen", "--preset", "tiny", "--frames", "60", "--out", &killed]);
    assert!(err.contains("different dataset"), "{err}");
}

#[test]
fn verify_names_a_deleted_frame_and_an_edited_label() {
    let d = scratch("tamper");
    gen(&d, &[]);
    std::fs::remove_file(format!("{d}/frames/00000003.png")).unwrap();
    let err = fails(&["dataset-gen", "verify", &d]);
    assert!(err.contains("frames/00000003.png: missing"), "{err}");

    let e = scratch("tamper-label");
    gen(&e, &[]);
    let path = format!("{e}/labels.jsonl");
    let text = std::fs::read_to_string(&path)
        .unwrap()
        .replacen("\"speed\":", "\"speed\":1", 1);
    std::fs::write(&path, text).unwrap();
    let err = fails(&["dataset-gen", "verify", &e]);
    assert!(err.contains("labels.jsonl: content changed"), "{err}");

    let f = scratch("tamper-view");
    gen(&f, &["--density", "high"]);
    let path = format!("{f}/labels.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let rec = lines
        .iter_mut()
        .find(|r| !r["objects"].as_array().unwrap().is_empty())
        .expect("a frame with objects");
    rec["objects"][0]["y"] = serde_json::json!(99.0);
    let moved: String = lines.iter().map(|r| format!("{r}\n")).collect();
    std::fs::write(&path, moved).unwrap();
    let err = fails(&["dataset-gen", "verify", &f]);
    assert!(err.contains("outside the view"), "{err}");
}

#[test]
fn show_draws_a_frame_and_sim_writes_a_gif() {
    let d = scratch("show");
    gen(&d, &[]);
    let png = format!("{d}/frame.png");
    ok(&["dataset-gen", "show", &d, "--frame", "2", "--out", &png]);
    let img = image_size(&png);
    assert_eq!(img, (32 * 4, 152 * 4));
    let gif = format!("{d}/ep.gif");
    let out = ok(&["sim", "--scenario", "overtaking", "--preset", "tiny", "--out", &gif]);
    assert!(out.contains("60 frames"), "{out}");
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));
}

fn image_size(path: &str) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert!(bytes.starts_with(b"\x89PNG"));
    let be = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    (be(16), be(20))
}
