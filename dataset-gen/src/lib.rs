//! dataset_gen: the built-in traffic simulator, the top-down camera and the
//! dataset recorder of bevpilot.

pub mod camera;
pub mod labels;
pub mod math;
pub mod schema;
pub mod seeds;
pub mod sim;
