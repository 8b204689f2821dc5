//! The record schema shared by every stage: one [`FrameRecord`] per line of
//! `labels.jsonl` (detector frames) and `logs/labels.jsonl` (10 Hz driving logs).
//!
//! Units: metres, m/s, m/s^2, degrees, seconds. Ego-frame axes: x right, y forward.

use serde::{Deserialize, Serialize};

use crate::camera::Weather;
use crate::sim::expert::Observation;
use crate::sim::scenario::{Density, ScenarioKind, Task};
use crate::sim::{ExpertControl, Road};

/// Version of the on-disk dataset format (records, layout, manifest).
pub const FORMAT_VERSION: u32 = 2;

/// One labelled vehicle in the ego frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectLabel {
    /// Vehicle id, stable within an episode.
    pub id: u32,
    /// Centre, x to the right [m].
    pub x: f64,
    /// Centre, y forward [m].
    pub y: f64,
    /// Width across the vehicle [m].
    pub w: f64,
    /// Length along the vehicle [m].
    pub l: f64,
    /// Heading relative to the ego [deg], [-180, 180), counter-clockwise.
    pub yaw: f64,
    /// Absolute speed [m/s].
    pub speed: f64,
    /// Velocity relative to the ego in the ego frame [m/s].
    pub vx: f64,
    pub vy: f64,
    /// Road frame: arc length ahead of the ego, centre to centre [m] (the
    /// road's own distance, so a car in the next lane on a curve is where the
    /// lanes say it is).
    pub ds: f64,
    /// Road frame: lateral position, from the lane-0 centre, positive to the left [m].
    pub d: f64,
    /// Road frame: along-road speed relative to the ego's [m/s].
    pub vs: f64,
    /// Road frame: lateral speed, positive to the left [m/s].
    pub vd: f64,
    /// Visible share of the box area, (0, 1].
    pub visibility: f64,
    /// Body colour in the clear-weather image (sRGB).
    pub color: [u8; 3],
}

impl ObjectLabel {
    /// A still, fully visible box at ego-frame (x, y) [m] of width `w`, length
    /// `l` [m] and yaw [deg]: a detection drawn or scored as a label.
    pub fn boxed(id: u32, x: f64, y: f64, w: f64, l: f64, yaw: f64) -> Self {
        Self {
            id,
            x,
            y,
            w,
            l,
            yaw,
            speed: 0.0,
            vx: 0.0,
            vy: 0.0,
            ds: 0.0,
            d: 0.0,
            vs: 0.0,
            vd: 0.0,
            visibility: 1.0,
            color: [0, 0, 0],
        }
    }
}

/// Ego state at the frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoState {
    /// Speed [m/s].
    pub speed: f64,
    /// The speed the driver cruises at on a free road (its cruise-control setting) [m/s].
    pub set_speed: f64,
    /// Longitudinal acceleration [m/s^2].
    pub accel: f64,
    /// Offset from the centre of its lane, positive to the left [m].
    pub lateral_offset: f64,
    /// Lane index, 0 = rightmost.
    pub lane: usize,
    /// Heading relative to the road [deg], counter-clockwise.
    pub heading: f64,
    /// World pose: position [m] and heading [deg].
    pub x: f64,
    pub y: f64,
    pub psi: f64,
    /// Frenet position: arc length and offset from the lane-0 centre [m].
    pub s: f64,
    pub d: f64,
}

impl EgoState {
    /// An ego centred in `lane` of a straight road along the world x axis
    /// (lane 0's centre at y = 0, lanes `lane_width` apart) at arc length `s`,
    /// driving at `speed`, its set speed 5 m/s higher.
    pub fn on_straight(s: f64, lane: usize, lane_width: f64, speed: f64) -> Self {
        let d = lane as f64 * lane_width;
        Self {
            speed,
            set_speed: speed + 5.0,
            accel: 0.0,
            lateral_offset: 0.0,
            lane,
            heading: 0.0,
            x: s,
            y: d,
            psi: 0.0,
            s,
            d,
        }
    }
}

/// Road context at the ego.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadInfo {
    pub lanes: usize,
    /// [m]
    pub lane_width: f64,
    /// Curvature of the reference line at the ego [1/m], positive to the left.
    pub curvature: f64,
}

/// One synchronized frame: the image path and the labels of the same sim state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameRecord {
    /// Frame index, unique in the dataset; the image is `frames/{frame:08}.png`.
    pub frame: u64,
    pub episode: u64,
    /// Decision step within the episode.
    pub step: u32,
    /// Simulation time [s].
    pub t: f64,
    pub scenario: ScenarioKind,
    pub task: Task,
    pub density: Density,
    pub weather: Weather,
    /// Image path relative to the file holding this record.
    pub image: String,
    pub ego: EgoState,
    pub road: RoadInfo,
    pub objects: Vec<ObjectLabel>,
    /// The expert's action decided at this state.
    pub control: ExpertControl,
}

/// Per-episode summary in `episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    pub episode: u64,
    pub seed: u64,
    pub scenario: ScenarioKind,
    pub density: Density,
    pub weather: Weather,
    pub decisions: usize,
    /// Id of the vehicle the ego hit, if any.
    pub collision: Option<u32>,
    pub off_road: bool,
    pub frames: usize,
    pub log_steps: usize,
    /// Held out of every training set (the detector's and the language model's).
    pub split: Split,
    /// Driven with perturbed execution (DART): its labels are the expert's
    /// undisturbed decisions at the states the noise led to.
    pub perturbed: bool,
    /// The fraction of its initial speed the ego started at, for a slow
    /// start (`perturb.slow_start`); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slow_start: Option<f64>,
    /// The road's geometry, so later stages can place detections on it (the map a car has).
    pub road: Road,
}

/// Which split an episode belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
}

impl FrameRecord {
    /// What the expert decides from: the record's own values, so a
    /// decision recomputed from a logged record equals the logged one.
    pub fn observation(&self) -> Observation<'_> {
        Observation {
            ego: &self.ego,
            road: &self.road,
            objects: &self.objects,
            task: self.task,
        }
    }
}

/// File name of detector frame / log step `index`.
pub fn image_name(index: u64) -> String {
    format!("frames/{index:08}.png")
}
