//! deploy: the tiny pipeline through `deploy eval`, the bundle on its own
//! (copied away, verified, tampered with), one episode as a GIF, `serve` on
//! good and malformed lines, a sharded evaluation merged back, and a
//! stopped evaluation resumed.

use std::io::Write;
use std::process::{Command, Stdio};

use serde_json::Value;

use crate::harness::{assert_contains_all, fails, ok, scratch};

fn json(path: &str) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"))).unwrap()
}

fn first_line(path: &str) -> Value {
    let text = std::fs::read_to_string(path).unwrap();
    serde_json::from_str(text.lines().next().unwrap()).unwrap()
}

/// Every episode's outcome without the wall-clock measurements.
fn outcomes(eval: &Value) -> Vec<Value> {
    let mut v: Vec<Value> = eval["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let mut e = e.clone();
            let o = e.as_object_mut().unwrap();
            o.retain(|k, _| !k.ends_with("_ms") && k != "decision_hz");
            e
        })
        .collect();
    v.sort_by_key(|e| e.to_string());
    v
}

#[test]
fn tiny_pipeline_through_deploy_eval_and_the_bundle_on_its_own() {
    let run = scratch("deploy");
    let out = ok(&["pipeline", "--preset", "tiny", "--run", &run]);
    assert_contains_all(
        &out,
        &[
            "deploy package: runs into",
            "deploy eval: runs into",
            "deploy dagger: round 1: the agent drove 3 episodes",
            "int4_w4a8: car_following",
            "eval.md",
        ],
    );

    // The evaluation: every (method, task) cell, seeds disjoint from training.
    let eval = json(&format!("{run}/eval/eval.json"));
    assert_eq!(eval["disjoint_from_training"], true);
    assert_eq!(eval["episodes"].as_array().unwrap().len(), 2 * 3 * 2);
    for method in ["int4_w4a8", "expert"] {
        for task in ["car_following", "overtaking", "mixed"] {
            let cell = &eval["methods"][method][task];
            let rate = cell["success_rate"]
                .as_f64()
                .unwrap_or_else(|| panic!("{method}/{task}: {cell}"));
            assert!((0.0..=1.0).contains(&rate), "{method}/{task}: {rate}");
            assert_eq!(cell["trials"], 2);
        }
    }
    assert_eq!(eval["methods"]["expert"]["car_following"]["success_rate"], 1.0);
    // One GIF per (task, failure cause) of the Int4 agent, named after them.
    let mut causes = std::collections::BTreeSet::new();
    for e in eval["episodes"].as_array().unwrap() {
        if e["method"] == "int4_w4a8" && e["success"] == false {
            causes.insert(format!(
                "{}_{}",
                e["task"].as_str().unwrap(),
                e["failure"].as_str().unwrap()
            ));
        }
    }
    let gifs: std::collections::BTreeSet<String> = std::fs::read_dir(format!("{run}/eval/failures"))
        .map(|d| d.map(|f| f.unwrap().file_name().into_string().unwrap()).collect())
        .unwrap_or_default();
    assert_eq!(gifs.len(), causes.len(), "{gifs:?} for {causes:?}");
    for c in &causes {
        assert!(
            gifs.iter()
                .any(|g| g.starts_with(&format!("int4_w4a8_{c}_")) && g.ends_with(".gif")),
            "{c}: {gifs:?}"
        );
    }
    let md = std::fs::read_to_string(format!("{run}/eval/eval.md")).unwrap();
    assert_contains_all(
        &md,
        &[
            "## car_following",
            "## overtaking",
            "## mixed",
            "| int4_w4a8 |",
            "| expert |",
        ],
    );

    dagger_round_is_a_run_of_its_own(&run, &eval);

    // A bundle copied anywhere verifies and drives with nothing else from the run.
    let elsewhere = scratch("bundle");
    let bundle = format!("{elsewhere}/agent");
    copy_dir(&format!("{run}/agent"), &bundle);
    assert!(ok(&["deploy", "verify", &bundle]).contains("ok"));
    let gif = format!("{elsewhere}/ep.gif");
    let trace = format!("{elsewhere}/ep.jsonl");
    let drove = ok(&[
        "deploy",
        "run",
        "--bundle",
        &bundle,
        "--preset",
        "tiny",
        "--scenario",
        "mixed",
        "--duration",
        "2",
        "--out",
        &gif,
        "--trace",
        &trace,
    ]);
    assert!(drove.contains("int4_w4a8: success"), "{drove}");
    let frames = {
        use image::AnimationDecoder;
        let file = std::io::BufReader::new(std::fs::File::open(&gif).unwrap());
        image::codecs::gif::GifDecoder::new(file).unwrap().into_frames().count()
    };
    assert!(frames >= 15, "{frames} frames in a 2 s episode at 10 Hz");
    // The trace: one line per decision, the agent's
    // command beside the expert's label for the same state.
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(rows.len() >= 15, "{} trace rows in a 2 s episode at 10 Hz", rows.len());
    for r in &rows {
        assert!(r["prompt"].as_str().unwrap().starts_with("scene v"), "{r}");
        assert!(r["answer"].as_str().unwrap().ends_with("<|end|>"), "{r}");
        for who in ["agent", "expert"] {
            assert!(r[who]["target_speed"].is_f64() && r[who]["maneuver"].is_string(), "{r}");
        }
    }

    serve_answers_good_lines_and_names_what_is_wrong_in_bad_ones(&run, &bundle);

    // Tampering: one changed byte, then a missing file, each named.
    let model = format!("{bundle}/model/model.safetensors");
    let original = std::fs::read(&model).unwrap();
    let mut bytes = original.clone();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&model, bytes).unwrap();
    assert!(fails(&["deploy", "verify", &bundle]).contains("model/model.safetensors"));
    std::fs::write(&model, original).unwrap();
    // The bundle names the prompt the model learned, from its control spec.
    let input = json(&format!("{bundle}/model/control.json"))["input"].clone();
    assert_eq!(input, "bev");
    assert_eq!(json(&format!("{bundle}/prompt.json"))["input"], input);
    std::fs::remove_file(format!("{bundle}/prompt.json")).unwrap();
    let err = fails(&["deploy", "verify", &bundle]);
    assert!(err.contains("prompt.json") && err.contains("missing"), "{err}");
    // A bundle of another prompt and answer format is refused by name.
    let manifest = format!("{bundle}/manifest.json");
    let mut m = json(&manifest);
    m["prompt_version"] = 4.into();
    std::fs::write(&manifest, m.to_string()).unwrap();
    let err = fails(&["deploy", "verify", &bundle]);
    assert!(
        err.contains("manifest.json") && err.contains("prompt_version 4"),
        "{err}"
    );

    // Two shards merged give the unsharded evaluation (a fixed latency makes it reproducible).
    let fixed = [
        "deploy",
        "eval",
        "--preset",
        "tiny",
        "--run",
        &run,
        "--latency",
        "50ms",
        "--tasks",
        "mixed",
    ];
    let shard = |i: &str| {
        let file = format!("{elsewhere}/shard{i}.json");
        ok(&[&fixed[..], &["--shard", &format!("{i}/2"), "--out", &file]].concat());
        file
    };
    let (a, b) = (shard("0"), shard("1"));
    let merged = format!("{elsewhere}/merged");
    ok(&["deploy", "merge", &a, &b, "--out", &merged]);
    ok(&[&fixed[..], &["--fresh"]].concat());
    let whole = json(&format!("{run}/eval/eval.json"));
    assert_eq!(whole["config"]["latency"]["fixed"], 0.05, "{}", whole["config"]);
    assert_eq!(outcomes(&json(&format!("{merged}/eval.json"))), outcomes(&whole));

    evaluation_killed_midway_resumes_its_finished_episodes(&run, &fixed, &whole);
}

/// A stopped `deploy eval` (its record still `running`, two episodes saved
/// in `.partial`) reruns only the other episodes: the saved ones are taken
/// as they are (one carries a marker no drive could give), the rest equal
/// the uninterrupted run's, and the scratch directory is gone at the end.
fn evaluation_killed_midway_resumes_its_finished_episodes(run: &str, args: &[&str], whole: &Value) {
    let dir = format!("{run}/eval");
    let record = format!("{dir}/stage.json");
    let mut rec = json(&record);
    rec["state"] = "running".into();
    std::fs::write(&record, rec.to_string()).unwrap();
    let partial = std::path::Path::new(&dir).join(deploy::checkpoint::PARTIAL);
    let episodes = whole["episodes"].as_array().unwrap();
    let mut marked: deploy::eval::EpisodeResult = serde_json::from_value(episodes[0].clone()).unwrap();
    marked.metrics.progress_m = 12345.0;
    deploy::checkpoint::save(&partial, &marked).unwrap();
    let other: deploy::eval::EpisodeResult = serde_json::from_value(episodes[3].clone()).unwrap();
    deploy::checkpoint::save(&partial, &other).unwrap();

    let out = ok(args);
    assert_contains_all(
        &out,
        &[
            "the last run did not finish (resuming)",
            "2 episodes taken from the stopped run",
        ],
    );
    let resumed = json(&format!("{dir}/eval.json"));
    assert_eq!(resumed["resumed_episodes"], 2);
    assert_eq!(resumed["episodes"][0]["progress_m"], 12345.0);
    let mut restored = resumed.clone();
    restored["episodes"][0]["progress_m"] = whole["episodes"][0]["progress_m"].clone();
    assert_eq!(outcomes(&restored), outcomes(whole));
    assert!(!partial.exists(), "{} is left behind", partial.display());
}

/// The tiny pipeline's DAgger round: the agent's own states labelled by the
/// expert, beside evenly spaced expert records, a fine-tune, its own bundle
/// and an evaluation on the same seeds, which keeps apart from the round's.
fn dagger_round_is_a_run_of_its_own(run: &str, eval: &Value) {
    let round = format!("{run}/dagger/1");
    let log = json(&format!("{round}/sft/data/dagger.json"));
    let seeds: Vec<u64> = log["rounds"][0]["seeds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap())
        .collect();
    assert_eq!(seeds.len(), 3, "{log}");
    let on_policy = log["rounds"][0]["records"].as_u64().unwrap();
    assert!(on_policy > 0, "{log}");
    let records: Vec<Value> = std::fs::read_to_string(format!("{round}/sft/data/train.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let theirs = records
        .iter()
        .filter(|r| r["episode"].as_u64().unwrap() >= deploy::dagger::EPISODE_BASE)
        .count() as u64;
    assert_eq!(theirs, on_policy);
    assert!(records.len() as u64 > on_policy, "expert records kept beside them");
    for r in &records {
        let answer = r["messages"][2]["content"].as_str().unwrap();
        assert!(answer.starts_with("<|spd_") && answer.ends_with("<|end|>"), "{answer}");
    }
    let again = json(&format!("{round}/eval/eval.json"));
    assert_eq!(again["disjoint_from_training"], true);
    assert_eq!(
        again["seeds"], eval["seeds"],
        "the same evaluation episodes as the first model's"
    );
    for task_seeds in again["seeds"].as_object().unwrap().values() {
        for s in task_seeds.as_array().unwrap() {
            assert!(!seeds.contains(&s.as_u64().unwrap()));
        }
    }
    assert!(std::path::Path::new(&format!("{round}/sft/merged/model.safetensors")).exists());
    assert!(ok(&["deploy", "verify", &format!("{round}/agent")]).contains("ok"));
}

fn serve_answers_good_lines_and_names_what_is_wrong_in_bad_ones(run: &str, bundle: &str) {
    let label = first_line(&format!("{run}/data/labels.jsonl"));
    let episode = first_line(&format!("{run}/data/episodes.jsonl"));
    let good = serde_json::json!({
        "id": 7,
        "image_path": format!("{run}/data/{}", label["image"].as_str().unwrap()),
        "t": 0.0,
        "ego": label["ego"],
        "road": episode["road"],
        "task": "keep_lane",
    });
    let mut no_speed = good.clone();
    no_speed["ego"].as_object_mut().unwrap().remove("speed");
    let lines = [
        "this is not json".to_string(),
        no_speed.to_string(),
        serde_json::json!({"id": 8, "image_png_base64": "%%%", "t": 0.0, "ego": label["ego"], "road": episode["road"], "task": "follow"}).to_string(),
        good.to_string(),
    ];
    let mut child = Command::new(env!("CARGO_BIN_EXE_bevpilot"))
        .args(["deploy", "serve", "--bundle", bundle])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all((lines.join("\n") + "\n").as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let answers: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(answers.len(), 4, "{answers:?}");
    assert!(
        answers[0]["error"].as_str().unwrap().contains("request"),
        "{}",
        answers[0]
    );
    assert!(
        answers[1]["error"].as_str().unwrap().contains("speed"),
        "{}",
        answers[1]
    );
    assert_eq!(answers[2]["id"], 8);
    assert!(
        answers[2]["error"].as_str().unwrap().contains("base64"),
        "{}",
        answers[2]
    );
    let a = &answers[3];
    assert_eq!(a["id"], 7, "{a}");
    assert!(
        a["command"]["target_speed"].is_number() && a["command"]["steer"].is_number(),
        "{a}"
    );
    assert!(
        a["maneuver"].is_string() && a["reason"].is_string() && a["times"].is_object(),
        "{a}"
    );
    assert!(
        a["intervened"].is_boolean()
            && a["intervention"]["held_lane"].is_boolean()
            && a["intervention"]["braked"].is_boolean(),
        "{a}"
    );
}

fn copy_dir(from: &str, to: &str) {
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let (src, dst) = (entry.path(), format!("{to}/{}", entry.file_name().to_string_lossy()));
        std::fs::create_dir_all(to).unwrap();
        if src.is_dir() {
            copy_dir(src.to_str().unwrap(), &dst);
        } else {
            std::fs::copy(&src, &dst).unwrap();
        }
    }
}
