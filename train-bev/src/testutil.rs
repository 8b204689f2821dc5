//! Small datasets for the unit tests, generated once per test process.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use bevpilot_core::Preset;
use dataset_gen::camera::{CameraConfig, Weather};
use dataset_gen::DatasetConfig;

/// A scratch directory, removed when dropped.
pub fn temp_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("bevpilot-train-bev-{name}-"))
        .tempdir()
        .expect("a temporary directory")
}

/// A dataset kept for the whole test process.
fn make(name: &str, cfg: DatasetConfig) -> PathBuf {
    let dir = temp_dir(name).keep();
    dataset_gen::generate(&cfg, &dir, None, false).expect("test dataset");
    dir
}

/// The tiny preset's dataset (48 x 96 frames).
pub fn tiny() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        make(
            "tiny",
            DatasetConfig {
                logs: false,
                ..DatasetConfig::preset(Preset::Tiny)
            },
        )
    })
}

/// Clear-weather frames at the quick size (128 x 256), where every car is
/// several pixels wide.
pub fn clear_quick_size() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        make(
            "clear",
            DatasetConfig {
                frames: 16,
                logs: false,
                weathers: vec![Weather::Clear],
                camera: CameraConfig::default(),
                ..DatasetConfig::preset(Preset::Tiny)
            },
        )
    })
}
