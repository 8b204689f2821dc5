//! The dataset as a pipeline stage: `RUN/data` from the preset's
//! configuration with the user's overrides; complete when its manifest and
//! every file it lists verify.

use std::path::PathBuf;

use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::{Preset, RunDir};

use crate::config::DatasetConfig;
use crate::dataset::{Shard, MANIFEST, PARTIAL};

pub struct DatasetStage {
    pub out: PathBuf,
    pub preset: Preset,
    pub cfg: DatasetConfig,
    pub shard: Option<Shard>,
}

impl DatasetStage {
    /// The preset's configuration with `overrides` (a JSON patch, `null` for
    /// none) merged in, written to `out`.
    pub fn new(
        out: PathBuf,
        preset: Preset,
        overrides: serde_json::Value,
        shard: Option<Shard>,
    ) -> crate::Result<Self> {
        let cfg = DatasetConfig::preset(preset).merged(overrides, "the dataset options")?;
        Ok(Self {
            out,
            preset,
            cfg,
            shard,
        })
    }

    /// `RUN/data` as `pipeline` makes it: the options the stage was last run
    /// with there, or the preset's.
    pub fn in_run(run: &RunDir, preset: Preset) -> crate::Result<Self> {
        let overrides = bevpilot_core::stage::remembered(&run.data());
        Self::new(run.data(), preset, overrides, None)
    }
}

impl Stage for DatasetStage {
    fn name(&self) -> &'static str {
        "dataset-gen"
    }

    fn dir(&self) -> PathBuf {
        self.out.clone()
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        Ok(Vec::new())
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        Ok(serde_json::json!({ "dataset": self.cfg, "shard": self.shard }))
    }

    fn options(&self) -> serde_json::Value {
        bevpilot_core::config::overrides_of(&DatasetConfig::preset(self.preset), &self.cfg)
    }

    fn outputs(&self) -> Vec<String> {
        vec![MANIFEST.into()]
    }

    fn verify(&self) -> Result<(), BoxError> {
        let report = crate::verify::verify(&self.out)?;
        match report.problems.first() {
            None => Ok(()),
            Some(p) => Err(format!("{} problems, first: {p}", report.problems.len()).into()),
        }
    }

    fn scratch(&self) -> Vec<PathBuf> {
        vec![self.out.join(PARTIAL)]
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        crate::generate(&self.cfg, &self.out, self.shard, progress)?;
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let m = crate::Manifest::load(&self.out)?;
        let bytes: u64 = m
            .files
            .keys()
            .filter_map(|f| std::fs::metadata(self.out.join(f)).ok())
            .map(|md| md.len())
            .sum();
        let c = &m.counts;
        Ok(format!(
            "{} episodes, {} frames ({} objects), {} log steps, {} expert failures, {:.1} MB",
            c.episodes,
            c.frames,
            c.objects,
            c.log_steps,
            c.failed_episodes,
            bytes as f64 / 1e6
        ))
    }
}
