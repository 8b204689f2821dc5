//! `bevpilot sft-lora data`: one chat record per logged decision of RUN/data,
//! scenes from RUN/bev's detector with the tracker (or from the labels),
//! split by episode into RUN/sft/data (RUN/sft/data_simplified for the
//! simplified prompt).

use std::path::PathBuf;
use std::time::Instant;

use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::{Preset, RunDir};
use dataset_gen::Dataset;
use serde::{Deserialize, Serialize};
use train_bev::{Detect, Detector};

use crate::control::SteerFit;
use crate::counterfactual::{
    Closing, CLEARED_SHARE, CLOSING_SHARE, PASSING_SHARE, PASS_BRAKE_SHARE, SIDE_SHARE, SPEED_SHARE, THRESHOLD_SHARE,
};
use crate::error::{Error, Result};
use crate::prompt::InputMode;
use crate::scenes::SceneSource;
use crate::sftdata::{build, write, DataOptions, DataStats, LabelSource, SteerReference, TRAIN, VAL};

pub const STATS: &str = "stats.json";

/// What a user may set; kept in the stage's record for `pipeline`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Options {
    pub scenes: SceneSource,
    pub input: InputMode,
    /// Output directory (default RUN/sft/data, or RUN/sft/data_simplified).
    pub out: Option<PathBuf>,
    /// `DataOptions::train_stride` (0 and 1: every decision).
    pub train_stride: u32,
    /// `DataOptions::steer_reference`.
    pub steer_reference: SteerReference,
    /// `DataOptions::steer_fit`.
    pub steer_fit: SteerFit,
    /// `DataOptions::labels`.
    pub labels: LabelSource,
    /// `Closing::share` of `DataOptions::closing` (`CLOSING_SHARE` unless set).
    pub closing_share: f64,
    /// `Closing::side_share` (`SIDE_SHARE` unless set).
    pub closing_side_share: f64,
    /// `Closing::cleared_share` (`CLEARED_SHARE` unless set).
    pub cleared_share: f64,
    /// `Closing::threshold_share` (`THRESHOLD_SHARE` unless set).
    #[serde(skip_serializing_if = "bevpilot_core::config::is_default")]
    pub threshold_share: f64,
    /// `Closing::passing_share` (`PASSING_SHARE` unless set). Always
    /// recorded, so a share set to 0 is remembered as 0; a record made
    /// before it existed had none (0), whatever the default is now.
    #[serde(default)]
    pub passing_share: f64,
    /// `Closing::speed_share` (`SPEED_SHARE` unless set), recorded the
    /// same way.
    #[serde(default)]
    pub speed_share: f64,
    /// `Closing::pass_brake_share` (`PASS_BRAKE_SHARE` unless set).
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub pass_brake_share: f64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            scenes: SceneSource::default(),
            input: InputMode::default(),
            out: None,
            train_stride: 0,
            steer_reference: SteerReference::default(),
            steer_fit: SteerFit::default(),
            labels: LabelSource::default(),
            closing_share: CLOSING_SHARE,
            closing_side_share: SIDE_SHARE,
            cleared_share: CLEARED_SHARE,
            threshold_share: THRESHOLD_SHARE,
            passing_share: PASSING_SHARE,
            speed_share: SPEED_SHARE,
            pass_brake_share: PASS_BRAKE_SHARE,
        }
    }
}

/// Builds the detector that runs over the logged frames from the trained
/// one (the binary hands in deploy's engine: the same detections, about
/// five times faster than burn's forward on the main job's frames).
pub type DetectorFor = fn(&Detector) -> train_bev::Result<Box<dyn Detect>>;

pub struct DataStage {
    pub run: RunDir,
    pub preset: Preset,
    pub opts: Options,
    /// None: burn's forward.
    pub detector_for: Option<DetectorFor>,
}

impl DataStage {
    pub fn new(run: RunDir, preset: Preset, opts: Options) -> Self {
        Self {
            run,
            preset,
            opts,
            detector_for: None,
        }
    }

    /// The stage with its detections from `f`'s detector.
    pub fn with_detector(self, f: DetectorFor) -> Self {
        Self {
            detector_for: Some(f),
            ..self
        }
    }

    /// What runs the detector (`burn` or `engine`), recorded in the stage's
    /// configuration: its detections agree to float rounding, so a score
    /// on a threshold may fall either way.
    fn detector_implementation(&self) -> &'static str {
        match self.detector_for {
            Some(_) => "engine",
            None => "burn",
        }
    }

    /// The stage as `pipeline` runs it: with the options recorded in RUN/sft/data.
    pub fn in_run(run: &RunDir, preset: Preset) -> Self {
        Self::new(run.clone(), preset, bevpilot_core::stage::remembered(&run.sft_data()))
    }

    fn dataset(&self) -> Result<Dataset> {
        Ok(Dataset::open(&self.run.data())?)
    }

    /// The resolved options written beside the records.
    pub fn data_options(&self) -> DataOptions {
        DataOptions {
            source: self.opts.scenes,
            input: self.opts.input,
            train_stride: self.opts.train_stride.max(1),
            steer_reference: self.opts.steer_reference,
            steer_fit: self.opts.steer_fit,
            labels: self.opts.labels,
            closing: Closing {
                share: self.opts.closing_share,
                side_share: self.opts.closing_side_share,
                cleared_share: self.opts.cleared_share,
                threshold_share: self.opts.threshold_share,
                passing_share: self.opts.passing_share,
                speed_share: self.opts.speed_share,
                pass_brake_share: self.opts.pass_brake_share,
            },
        }
    }
}

impl Stage for DataStage {
    fn name(&self) -> &'static str {
        "sft-lora data"
    }

    fn dir(&self) -> PathBuf {
        self.opts.out.clone().unwrap_or_else(|| match self.opts.input {
            InputMode::Bev | InputMode::BevGaps => self.run.sft_data(),
            InputMode::Simplified => self.run.sft_data_simplified(),
        })
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        let mut v = vec![Input::new(
            "dataset manifest",
            self.run.data().join(dataset_gen::dataset::MANIFEST),
            "dataset-gen",
        )];
        if self.opts.scenes == SceneSource::Detector {
            for f in [train_bev::detector::WEIGHTS, train_bev::detector::MANIFEST] {
                v.push(Input::with_hint(
                    format!("detector {f}"),
                    self.run.bev().join(f),
                    "train the detector with `bevpilot train-bev`, or use --scenes gt",
                ));
            }
        }
        Ok(v)
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        // The prompt format and the control tokens' references are part of
        // what the records are.
        let mut v = serde_json::to_value(self.data_options())?;
        v["prompt_version"] = crate::prompt::PROMPT_VERSION.into();
        let aim = self.opts.steer_reference;
        v["steer_feedforward"] = serde_json::to_value(crate::sftdata::steer_feedforward(aim))?;
        if self.opts.scenes == SceneSource::Detector {
            v["detector"] = self.detector_implementation().into();
        }
        Ok(v)
    }

    fn options(&self) -> serde_json::Value {
        serde_json::to_value(&self.opts).expect("options serialize")
    }

    fn outputs(&self) -> Vec<String> {
        vec![TRAIN.into(), VAL.into(), crate::control::CONTROL.into(), STATS.into()]
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        let start = Instant::now();
        let ds = self.dataset()?;
        let detector: Option<Box<dyn Detect>> = match self.opts.scenes {
            SceneSource::Detector => {
                let det = Detector::load(&self.run.bev()).map_err(|e| {
                    Error::Invalid(format!(
                        "loading the detector in {} (train it with `bevpilot train-bev`, or use --scenes gt): {e}",
                        self.run.bev().display()
                    ))
                })?;
                Some(match self.detector_for {
                    Some(f) => f(&det).map_err(|e| {
                        Error::Invalid(format!(
                            "running the detector in {} on the engine: {e}",
                            self.run.bev().display()
                        ))
                    })?,
                    None => Box::new(det),
                })
            }
            SceneSource::Gt => None,
        };
        let opts = self.data_options();
        opts.closing.check()?;
        let (train, val, spec, lead) = build(&ds, detector.as_deref(), &opts)?;
        write(&self.dir(), &train, &val, &opts, &spec, lead)?;
        if progress {
            println!("sft-lora data: built in {:.1} s", start.elapsed().as_secs_f64());
        }
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let s: DataStats = bevpilot_core::config::load(&self.dir().join(STATS))?;
        let lead = &s.lead_reasons_without_lead;
        Ok(format!(
            "{} train / {} val records ({} / {} episodes; validation episodes by scenario {:?}), mean prompt {:.0} chars, {:.1} agents per scene\n\
             train maneuvers {:?} ({} of them counterfactuals)\n\
             control: speed change from {}, {} bins over +-{} m/s (mu {}), steering {} bins over +-{:.4}; one steering bin = {:.3} m/s^2 of lateral acceleration at 30 m/s\n\
             lead-related reasons with no vehicle ahead in the ego lane: {:.1} % in the labels, {:.1} % in the scenes (of {})",
            s.train,
            s.val,
            s.train_episodes,
            s.val_episodes,
            s.val_episodes_by_scenario,
            s.mean_prompt_chars,
            s.mean_agents,
            s.train_maneuvers,
            s.train_counterfactuals,
            match s.control.hold_accel_s {
                0.0 => "the current speed".to_string(),
                h => format!("holding the acceleration {h} s"),
            },
            s.control.speed.bins,
            s.control.speed.range,
            s.control.speed.mu,
            s.control.steer.bins,
            s.control.steer.range,
            s.steer_bin_lat_accel_mps2_at_30,
            100.0 * lead.labels,
            100.0 * lead.scenes,
            lead.decisions
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unused(_: &Detector) -> train_bev::Result<Box<dyn Detect>> {
        Err(train_bev::Error::Invalid("not run".into()))
    }

    /// What runs the detector is part of the stage's configuration (so a
    /// record built by the other one reruns), and only when one runs.
    #[test]
    fn the_configuration_names_the_detector_that_runs() {
        let run = RunDir::new(std::path::Path::new("no/such/run"));
        let detector = |stage: DataStage| stage.config().unwrap()["detector"].clone();
        let on = |scenes| Options {
            scenes,
            ..Options::default()
        };
        let plain = DataStage::new(run.clone(), Preset::Tiny, on(SceneSource::Detector));
        assert_eq!(detector(plain), "burn");
        let engine = DataStage::new(run.clone(), Preset::Tiny, on(SceneSource::Detector)).with_detector(unused);
        assert_eq!(detector(engine), "engine");
        let gt = DataStage::new(run, Preset::Tiny, on(SceneSource::Gt)).with_detector(unused);
        assert!(detector(gt).is_null());
    }

    /// `pipeline` remembers the recorded options: a draw turned off stays
    /// off, one at its default stays at it, and a record made before the
    /// passing and ego-speed draws existed (and before they were on by
    /// default) had none.
    #[test]
    fn recorded_shares_are_remembered_as_set() {
        let back = |o: &Options| -> Options { serde_json::from_value(serde_json::to_value(o).unwrap()).unwrap() };
        let off = Options {
            passing_share: 0.0,
            speed_share: 0.0,
            ..Options::default()
        };
        assert_eq!(back(&off), off);
        assert_eq!(back(&Options::default()), Options::default());
        assert_eq!(Options::default().passing_share, PASSING_SHARE);
        let mut old = serde_json::to_value(Options::default()).unwrap();
        let fields = old.as_object_mut().unwrap();
        fields.remove("passing_share");
        fields.remove("speed_share");
        let old: Options = serde_json::from_value(old).unwrap();
        assert_eq!((old.passing_share, old.speed_share), (0.0, 0.0));
    }
}
