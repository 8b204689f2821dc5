//! The stage protocol. Every stage (dataset-gen, train-bev, sft-lora data /
//! base / train, quantize-gptq, deploy package / eval) names what it reads,
//! what it writes and its resolved configuration; [`ensure`] runs it only
//! when it is not complete, and says why.
//!
//! A stage is **complete** when its record `DIR/stage.json` says it finished,
//! every output it lists exists with the hash it recorded (and the stage's
//! own deeper check passes), and its **fingerprint** equals the recorded
//! one. The fingerprint is the SHA-256 of the resolved configuration and of
//! the contents of every input file, so retraining the detector reruns every
//! stage after it, and a changed preset default reruns the stage it touches.
//!
//! The record is written when a stage starts (state `running`) and again
//! when it finishes (`complete`, with its outputs' hashes). Resumable state
//! (checkpoints, finished episodes) is kept only while the fingerprint
//! stays the same: a run with other inputs or another configuration starts
//! over. The options a user gave a stage command (`--seed`, `--config`, ...)
//! are kept in the record too, so `pipeline` continues a run directory with
//! them rather than with the preset's defaults.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};
use crate::io::{sha256_file, sha256_hex, write_json};

pub const RECORD: &str = "stage.json";

/// A stage's failure, whatever crate it comes from (the chain of sources is kept).
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// One input file of a stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Input {
    /// Its name in the record (`data manifest`, `detector weights`).
    pub label: String,
    pub path: PathBuf,
    /// What to do when it is missing (which command makes it).
    pub hint: String,
}

impl Input {
    /// An input made by `bevpilot {made_by}`.
    pub fn new(label: impl Into<String>, path: impl Into<PathBuf>, made_by: &str) -> Self {
        Self::with_hint(label, path, format!("run `bevpilot {made_by}` first"))
    }

    pub fn with_hint(label: impl Into<String>, path: impl Into<PathBuf>, hint: impl Into<String>) -> Self {
        Self {
            label: label.into(),
            path: path.into(),
            hint: hint.into(),
        }
    }
}

pub trait Stage {
    /// The stage's name as on the command line (`train-bev`, `sft-lora data`).
    fn name(&self) -> &'static str;
    /// The directory it writes (its record goes there).
    fn dir(&self) -> PathBuf;
    /// The files it reads (an error when they cannot even be named, such
    /// as a model id that does not resolve).
    fn inputs(&self) -> Result<Vec<Input>, BoxError>;
    /// Its resolved configuration.
    fn config(&self) -> Result<serde_json::Value, BoxError>;
    /// The options the user gave it, kept for the next `pipeline` (see the module docs).
    fn options(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
    /// Its outputs, relative to [`Stage::dir`], hashed into the record.
    fn outputs(&self) -> Vec<String>;
    /// A deeper check of finished outputs than their hashes (a dataset's
    /// every file, say).
    fn verify(&self) -> Result<(), BoxError> {
        Ok(())
    }
    /// Resumable state, discarded when the fingerprint changes.
    fn scratch(&self) -> Vec<PathBuf> {
        Vec::new()
    }
    /// Does the work (resuming from its scratch state when there is some).
    fn run(&self, progress: bool) -> Result<(), BoxError>;
    /// A few lines on the finished outputs (from their metrics).
    fn report(&self) -> Result<String, BoxError>;
}

/// What `DIR/stage.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub stage: String,
    /// `running` or `complete`.
    pub state: String,
    pub fingerprint: String,
    pub config: serde_json::Value,
    #[serde(default)]
    pub options: serde_json::Value,
    /// sha256 of each input, by label.
    pub inputs: BTreeMap<String, String>,
    /// sha256 of each output, by path relative to the stage directory.
    #[serde(default)]
    pub outputs: BTreeMap<String, String>,
    pub generator: String,
}

impl Record {
    pub fn load(dir: &Path) -> Option<Self> {
        crate::config::load(&dir.join(RECORD)).ok()
    }
}

/// The options recorded for the stage writing `dir`, or the defaults.
pub fn remembered<O: serde::de::DeserializeOwned + Default>(dir: &Path) -> O {
    Record::load(dir)
        .and_then(|r| serde_json::from_value(r.options).ok())
        .unwrap_or_default()
}

/// Whether a stage has to run, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Status {
    Complete,
    /// It runs; the reason.
    Run(String),
}

fn inputs_hashed(stage: &dyn Stage) -> Result<BTreeMap<String, String>, BoxError> {
    let mut out = BTreeMap::new();
    for i in stage.inputs()? {
        if !i.path.exists() {
            return Err(Error::Invalid(format!(
                "{}: its input {} ({}) is missing: {}",
                stage.name(),
                i.label,
                i.path.display(),
                i.hint
            ))
            .into());
        }
        out.insert(i.label, sha256_file(&i.path)?);
    }
    Ok(out)
}

fn fingerprint(config: &serde_json::Value, inputs: &BTreeMap<String, String>) -> String {
    let doc = serde_json::json!({ "config": config, "inputs": inputs });
    sha256_hex(&serde_json::to_vec(&doc).expect("JSON serializes"))
}

/// The stage's status now, and its current fingerprint and input hashes.
pub fn status(stage: &dyn Stage) -> Result<(Status, String, BTreeMap<String, String>), BoxError> {
    let inputs = inputs_hashed(stage)?;
    let config = stage.config()?;
    let fp = fingerprint(&config, &inputs);
    let dir = stage.dir();
    let Some(rec) = Record::load(&dir) else {
        return Ok((Status::Run("no finished run in its directory".into()), fp, inputs));
    };
    let why = if rec.fingerprint != fp {
        let changed: Vec<&String> = inputs
            .iter()
            .filter(|(k, v)| rec.inputs.get(*k) != Some(v))
            .map(|(k, _)| k)
            .collect();
        if !changed.is_empty() {
            let names: Vec<&str> = changed.iter().map(|s| s.as_str()).collect();
            Some(format!("its input changed: {}", names.join(", ")))
        } else {
            Some("its configuration changed".into())
        }
    } else if rec.state != "complete" {
        Some("the last run did not finish (resuming)".into())
    } else {
        let mut bad = None;
        for (rel, hash) in &rec.outputs {
            let p = dir.join(rel);
            if !p.exists() {
                bad = Some(format!("output {rel} is missing"));
                break;
            }
            if sha256_file(&p)? != *hash {
                bad = Some(format!("output {rel} changed since it was written"));
                break;
            }
        }
        match bad {
            Some(b) => Some(b),
            None => stage.verify().err().map(|e| format!("its outputs do not verify ({e})")),
        }
    };
    Ok((why.map_or(Status::Complete, Status::Run), fp, inputs))
}

/// What [`ensure`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    Skipped,
    /// It ran; why it had to.
    Ran(String),
}

/// Runs `stage` unless it is complete (or runs it anyway when `force`),
/// discarding its scratch state when the fingerprint changed, and records
/// the result; `on_start(reason)` is called before it runs.
pub fn ensure(
    stage: &dyn Stage,
    force: bool,
    progress: bool,
    on_start: &mut dyn FnMut(&str),
) -> Result<Outcome, BoxError> {
    let (st, fp, inputs) = status(stage)?;
    let reason = match st {
        Status::Complete if !force => return Ok(Outcome::Skipped),
        Status::Complete => "asked to start over".to_string(),
        Status::Run(r) => r,
    };
    on_start(&reason);
    let dir = stage.dir();
    let keep_scratch = !force && Record::load(&dir).is_some_and(|r| r.fingerprint == fp);
    if !keep_scratch {
        for s in stage.scratch() {
            if s.exists() {
                std::fs::remove_dir_all(&s).at(&s)?;
            }
        }
    }
    let mut rec = Record {
        stage: stage.name().into(),
        state: "running".into(),
        fingerprint: fp,
        config: stage.config()?,
        options: stage.options(),
        inputs,
        outputs: BTreeMap::new(),
        generator: format!("bevpilot {}", env!("CARGO_PKG_VERSION")),
    };
    std::fs::create_dir_all(&dir).at(&dir)?;
    write_json(&dir.join(RECORD), &rec)?;
    stage.run(progress)?;
    for rel in stage.outputs() {
        let p = dir.join(&rel);
        if !p.exists() {
            return Err(Error::Invalid(format!("{}: finished without writing {}", stage.name(), p.display())).into());
        }
        rec.outputs.insert(rel, sha256_file(&p)?);
    }
    rec.state = "complete".into();
    write_json(&dir.join(RECORD), &rec)?;
    Ok(Outcome::Ran(reason))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    /// Copies its input to `out.txt` with a prefix from its config.
    struct Copy {
        dir: PathBuf,
        input: PathBuf,
        prefix: String,
        runs: Cell<usize>,
    }

    impl Stage for Copy {
        fn name(&self) -> &'static str {
            "copy"
        }
        fn dir(&self) -> PathBuf {
            self.dir.clone()
        }
        fn inputs(&self) -> Result<Vec<Input>, BoxError> {
            Ok(vec![Input::new("source", &self.input, "make-source")])
        }
        fn config(&self) -> Result<serde_json::Value, BoxError> {
            Ok(serde_json::json!({ "prefix": self.prefix }))
        }
        fn outputs(&self) -> Vec<String> {
            vec!["out.txt".into()]
        }
        fn scratch(&self) -> Vec<PathBuf> {
            vec![self.dir.join("partial")]
        }
        fn run(&self, _: bool) -> Result<(), BoxError> {
            self.runs.set(self.runs.get() + 1);
            let text = std::fs::read_to_string(&self.input)?;
            std::fs::write(self.dir.join("out.txt"), format!("{}{text}", self.prefix))?;
            Ok(())
        }
        fn report(&self) -> Result<String, BoxError> {
            Ok(String::new())
        }
    }

    #[test]
    fn a_stage_reruns_exactly_when_its_inputs_config_or_outputs_change() {
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("in.txt");
        let mut s = Copy {
            dir: tmp.path().join("stage"),
            input: input.clone(),
            prefix: "a".into(),
            runs: Cell::new(0),
        };
        let e = ensure(&s, false, false, &mut |_| {}).unwrap_err().to_string();
        assert!(e.contains("source") && e.contains("bevpilot make-source"), "{e}");
        std::fs::write(&input, "1").unwrap();
        assert!(
            matches!(ensure(&s, false, false, &mut |_| {}).unwrap(), Outcome::Ran(r) if r.contains("no finished run"))
        );
        assert_eq!(ensure(&s, false, false, &mut |_| {}).unwrap(), Outcome::Skipped);
        std::fs::write(&input, "2").unwrap();
        assert!(
            matches!(ensure(&s, false, false, &mut |_| {}).unwrap(), Outcome::Ran(r) if r.contains("input changed: source"))
        );
        // Scratch state survives a rerun with the same fingerprint, not a changed one.
        std::fs::create_dir_all(s.dir.join("partial")).unwrap();
        s.prefix = "b".into();
        assert!(
            matches!(ensure(&s, false, false, &mut |_| {}).unwrap(), Outcome::Ran(r) if r.contains("configuration"))
        );
        assert!(!s.dir.join("partial").exists());
        assert_eq!(std::fs::read_to_string(s.dir.join("out.txt")).unwrap(), "b2");
        std::fs::write(s.dir.join("out.txt"), "tampered").unwrap();
        assert!(
            matches!(ensure(&s, false, false, &mut |_| {}).unwrap(), Outcome::Ran(r) if r.contains("out.txt changed"))
        );
        assert_eq!(ensure(&s, false, false, &mut |_| {}).unwrap(), Outcome::Skipped);
        assert!(matches!(ensure(&s, true, false, &mut |_| {}).unwrap(), Outcome::Ran(_)));
        assert_eq!(s.runs.get(), 5);
    }
}
