//! Scenario, task and traffic configuration: typed, with units, JSON-overridable.

use serde::{Deserialize, Serialize};

/// The three evaluation scenarios of the study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenarioKind {
    /// Follow a lead vehicle that changes speed and brakes hard.
    CarFollowing,
    /// Pass a slow lead vehicle and return to the lane.
    Overtaking,
    /// An instruction schedule switches tasks mid-episode.
    Mixed,
}

impl ScenarioKind {
    pub const ALL: [ScenarioKind; 3] = [Self::CarFollowing, Self::Overtaking, Self::Mixed];
}

/// A task instruction given to the ego driver. Lane targets are absolute
/// (lane 0 is the rightmost), so whether a task is done is visible from the
/// ego's own lane: no policy needs to remember what it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    KeepLane,
    Follow,
    /// Move into lane `to`, one lane at a time, when the gap allows.
    ChangeLane {
        to: usize,
    },
    /// Pass the slower vehicle ahead and return to lane `back_to`.
    Overtake {
        back_to: usize,
    },
}

impl Task {
    /// The instruction as the prompt states it.
    pub fn text(&self) -> String {
        match self {
            Task::KeepLane => "keep lane".into(),
            Task::Follow => "follow".into(),
            Task::ChangeLane { to } => format!("change to lane {to}"),
            Task::Overtake { back_to } => format!("overtake, return to lane {back_to}"),
        }
    }

    /// The task's name without its lane (`change_lane`).
    pub fn kind_name(&self) -> &'static str {
        match self {
            Task::KeepLane => "keep_lane",
            Task::Follow => "follow",
            Task::ChangeLane { .. } => "change_lane",
            Task::Overtake { .. } => "overtake",
        }
    }
}

/// What an instruction schedule draws: a task relative to the ego, resolved
/// into an absolute [`Task`] from the ego's lane when it starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    KeepLane,
    Follow,
    Overtake,
    ChangeLeft,
    ChangeRight,
}

impl TaskKind {
    pub const ALL: [TaskKind; 5] = [
        Self::KeepLane,
        Self::Follow,
        Self::Overtake,
        Self::ChangeLeft,
        Self::ChangeRight,
    ];

    /// The absolute task for an ego in `lane` of a road of `lanes`: a change
    /// with no lane on that side goes to the other side; an overtake returns
    /// to the lane it starts in.
    pub fn resolve(self, lane: usize, lanes: usize) -> Task {
        let left = (lane + 1 < lanes).then_some(lane + 1);
        let right = lane.checked_sub(1);
        match self {
            TaskKind::KeepLane => Task::KeepLane,
            TaskKind::Follow => Task::Follow,
            TaskKind::Overtake => Task::Overtake { back_to: lane },
            TaskKind::ChangeLeft => left.or(right).map_or(Task::KeepLane, |to| Task::ChangeLane { to }),
            TaskKind::ChangeRight => right.or(left).map_or(Task::KeepLane, |to| Task::ChangeLane { to }),
        }
    }
}

/// Traffic density around the ego.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Density {
    Low,
    Medium,
    High,
}

impl Density {
    pub const ALL: [Density; 3] = [Self::Low, Self::Medium, Self::High];
}

/// Traffic model parameters and their randomization ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficConfig {
    /// Vehicles per km per lane for low, medium, high density.
    pub vehicles_per_km_lane: [f64; 3],
    /// Traffic is kept in this window around the ego: [behind, ahead] [m].
    pub window_m: [f64; 2],
    /// Desired-speed range of traffic in lane 0 [m/s]; each lane to the left adds
    /// `lane_speed_step_mps`.
    pub desired_speed_mps: [f64; 2],
    /// Desired-speed increase per lane to the left [m/s].
    pub lane_speed_step_mps: f64,
    /// IDM maximum acceleration a [m/s^2] (range).
    pub accel_mps2: [f64; 2],
    /// IDM comfortable deceleration b [m/s^2] (range).
    pub comfort_decel_mps2: [f64; 2],
    /// IDM time headway T [s] (range).
    pub time_headway_s: [f64; 2],
    /// IDM jam distance s0 [m] (range).
    pub jam_distance_m: [f64; 2],
    /// IDM exponent delta.
    pub delta: f64,
    /// MOBIL politeness p (range).
    pub politeness: [f64; 2],
    /// MOBIL minimum gain a_th [m/s^2].
    pub min_gain_mps2: f64,
    /// MOBIL maximum braking imposed on the new follower b_safe [m/s^2].
    pub max_imposed_braking_mps2: f64,
    /// Duration of a lane change [s] (range).
    pub lane_change_s: [f64; 2],
    /// Pause after a lane change before the next one [s].
    pub lane_change_cooldown_s: f64,
    /// Share of trucks (longer, wider, slower).
    pub truck_share: f64,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            vehicles_per_km_lane: [6.0, 12.0, 20.0],
            window_m: [150.0, 350.0],
            desired_speed_mps: [20.0, 26.0],
            lane_speed_step_mps: 2.0,
            accel_mps2: [2.5, 3.5],
            comfort_decel_mps2: [4.0, 6.0],
            time_headway_s: [1.2, 1.8],
            jam_distance_m: [4.0, 6.0],
            delta: 4.0,
            politeness: [0.0, 0.3],
            min_gain_mps2: 0.2,
            max_imposed_braking_mps2: 2.0,
            lane_change_s: [3.0, 5.0],
            lane_change_cooldown_s: 4.0,
            truck_share: 0.1,
        }
    }
}

/// The ego driver (expert autopilot) parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EgoConfig {
    /// Desired cruising speed range [m/s].
    pub desired_speed_mps: [f64; 2],
    /// Time headway kept to a lead [s].
    pub time_headway_s: f64,
    /// Jam distance [m].
    pub jam_distance_m: f64,
    /// Maximum acceleration [m/s^2].
    pub accel_mps2: f64,
    /// Comfortable deceleration [m/s^2].
    pub comfort_decel_mps2: f64,
    /// Duration of a lane change [s].
    pub lane_change_s: f64,
    /// Time constant of the speed controller that turns a target speed into an
    /// acceleration, a = (v_target - v) / tau [s].
    pub speed_tau_s: f64,
    /// Largest speed a target may name [m/s] (the top of the control range).
    pub max_speed_mps: f64,
}

impl Default for EgoConfig {
    fn default() -> Self {
        Self {
            desired_speed_mps: [22.0, 28.0],
            time_headway_s: 1.5,
            jam_distance_m: 5.0,
            accel_mps2: 2.0,
            comfort_decel_mps2: 3.0,
            lane_change_s: 4.0,
            speed_tau_s: 1.0,
            max_speed_mps: 40.0,
        }
    }
}

/// `car_following`: a scripted lead with speed changes and hard-brake events.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CarFollowingConfig {
    /// Initial bumper gap to the lead [m] (range).
    pub lead_gap_m: [f64; 2],
    /// Lead cruising speeds [m/s] (range).
    pub lead_speed_mps: [f64; 2],
    /// Time between lead events [s] (range).
    pub event_interval_s: [f64; 2],
    /// Probability that a lead event is a hard brake (otherwise a speed change).
    pub hard_brake_probability: f64,
    /// Hard-brake deceleration [m/s^2] (range, positive; up to 6).
    pub hard_brake_decel_mps2: [f64; 2],
    /// Hard-brake duration [s] (range).
    pub hard_brake_s: [f64; 2],
    /// Acceleration used for ordinary speed changes [m/s^2].
    pub speed_change_accel_mps2: f64,
}

impl Default for CarFollowingConfig {
    fn default() -> Self {
        Self {
            lead_gap_m: [25.0, 45.0],
            lead_speed_mps: [12.0, 26.0],
            event_interval_s: [4.0, 8.0],
            hard_brake_probability: 0.4,
            hard_brake_decel_mps2: [3.0, 6.0],
            hard_brake_s: [1.0, 2.5],
            speed_change_accel_mps2: 1.5,
        }
    }
}

/// `overtaking`: a slow lead in the ego lane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OvertakingConfig {
    /// Initial bumper gap to the slow lead [m] (range).
    pub lead_gap_m: [f64; 2],
    /// Speed of the slow lead [m/s] (range).
    pub lead_speed_mps: [f64; 2],
}

impl Default for OvertakingConfig {
    fn default() -> Self {
        Self {
            lead_gap_m: [40.0, 80.0],
            lead_speed_mps: [8.0, 15.0],
        }
    }
}

/// `mixed`: a schedule of task instructions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MixedConfig {
    /// Time between instruction switches [s] (range).
    pub switch_interval_s: [f64; 2],
    /// Tasks the schedule draws from.
    pub tasks: Vec<TaskKind>,
    /// Initial bumper gap to the lead [m] (range).
    pub lead_gap_m: [f64; 2],
    /// Lead cruising speed [m/s] (range).
    pub lead_speed_mps: [f64; 2],
}

impl Default for MixedConfig {
    fn default() -> Self {
        Self {
            switch_interval_s: [6.0, 12.0],
            tasks: TaskKind::ALL.to_vec(),
            lead_gap_m: [30.0, 60.0],
            lead_speed_mps: [14.0, 20.0],
        }
    }
}

/// Everything that defines an episode besides its seed, kind and density.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// Episode length [s].
    pub duration_s: f64,
    /// Physics rate [Hz].
    pub physics_hz: u32,
    /// Decision rate [Hz]; the ego control holds between decisions.
    pub decision_hz: u32,
    pub road: super::road::RoadConfig,
    pub traffic: TrafficConfig,
    pub ego: EgoConfig,
    pub car_following: CarFollowingConfig,
    pub overtaking: OvertakingConfig,
    pub mixed: MixedConfig,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            duration_s: 30.0,
            physics_hz: 20,
            decision_hz: 10,
            road: Default::default(),
            traffic: Default::default(),
            ego: Default::default(),
            car_following: Default::default(),
            overtaking: Default::default(),
            mixed: Default::default(),
        }
    }
}

impl ScenarioConfig {
    pub fn dt(&self) -> f64 {
        1.0 / self.physics_hz as f64
    }

    /// Physics steps per decision.
    pub fn substeps(&self) -> usize {
        (self.physics_hz / self.decision_hz.max(1)).max(1) as usize
    }

    /// Decisions per episode.
    pub fn decisions(&self) -> usize {
        (self.duration_s * self.decision_hz as f64).round() as usize
    }
}
