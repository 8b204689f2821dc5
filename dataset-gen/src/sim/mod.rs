//! The built-in traffic simulator: a multi-lane road, bicycle-model vehicles with
//! rapier2d contact detection, IDM/MOBIL traffic and an expert ego autopilot.

pub mod episode;
pub mod expert;
pub mod idm;
pub mod lateral;
pub mod neighbours;
pub mod physics;
pub mod road;
pub mod scenario;
pub mod vehicle;
pub mod world;

pub use episode::{Episode, EpisodeSpec, Outcome};
pub use expert::{decide, ExpertControl, ExpertParams, Maneuver, Observation, Reason};
pub use road::{Road, RoadConfig};
pub use scenario::{Density, ScenarioConfig, ScenarioKind, Task, TaskKind};
pub use world::{Agent, EgoCommand, World};
