//! Small datasets for the unit tests, generated once per test process.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use dataset_gen::camera::{CameraConfig, Weather};
use dataset_gen::{DatasetConfig, Preset};

pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bevpilot-train-bev-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn make(name: &str, cfg: DatasetConfig) -> PathBuf {
    let dir = temp_dir(name);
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
