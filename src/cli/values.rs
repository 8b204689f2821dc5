//! Command-line spellings of the library enums (clap's `ValueEnum`; the
//! libraries carry no clap derives), each converting into its library type.

use bevpilot_core::config::Bound;
use clap::ValueEnum;

/// A clap value enum mirroring a library enum variant for variant.
macro_rules! mirror {
    ($(#[$meta:meta])* $name:ident => $target:path { $($variant:ident),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
        #[value(rename_all = "snake_case")]
        pub enum $name {
            $($variant),+
        }

        impl From<$name> for $target {
            fn from(v: $name) -> Self {
                match v {
                    $($name::$variant => <$target>::$variant),+
                }
            }
        }
    };
}

mirror!(
    /// Size preset.
    Preset => bevpilot_core::Preset { Tiny, Quick, Paper }
);
mirror!(
    /// What a DAgger round's fine-tune starts from.
    DaggerFrom => deploy::dagger::FineTuneFrom { Sft, Previous }
);
mirror!(Scenario => dataset_gen::sim::ScenarioKind { CarFollowing, Overtaking, Mixed });
mirror!(Weather => dataset_gen::camera::Weather { Clear, Rain, Fog });
mirror!(Density => dataset_gen::sim::Density { Low, Medium, High });
mirror!(FilterMode => dataset_gen::labels::FilterMode { Center, Full, Clip });
mirror!(Device => bevpilot_core::train::DeviceKind { Flex, Ndarray });
mirror!(SceneSource => sft_lora::scenes::SceneSource { Detector, Gt });
mirror!(InputMode => sft_lora::prompt::InputMode { Bev, BevGaps, Simplified });
mirror!(SteerReference => sft_lora::sftdata::SteerReference { OwnLane, ManeuverLane });
mirror!(SteerFit => sft_lora::control::SteerFit { Pooled, PerManeuver });
mirror!(LabelSource => sft_lora::sftdata::LabelSource { Logged, Scene });
mirror!(SpeedDecoding => sft_lora::grammar::SpeedDecoding { Median, Mean });
mirror!(Method => deploy::Method { Int4W4a8, Int4Exact, Fp32Engine, Fp32Burn, Expert, ExpertDetector });

/// The values a list flag names, or all of the library's when it is absent.
pub fn all_or<A: Copy + Into<T>, T: Clone>(given: &[A], all: &[T]) -> Vec<T> {
    if given.is_empty() {
        all.to_vec()
    } else {
        given.iter().map(|&a| a.into()).collect()
    }
}

/// A `--speed-gain` value: a positive, finite factor.
pub fn positive_gain(s: &str) -> Result<f64, String> {
    Bound::Positive.parse(s)
}

/// A `--commit-s` value: a non-negative, finite number of seconds.
pub fn seconds(s: &str) -> Result<f64, String> {
    Bound::NonNegative.parse(s)
}

/// A `--closing-share`-like value: a share in [0, 1].
pub fn share(s: &str) -> Result<f64, String> {
    Bound::Share.parse(s)
}

/// Who steers a lane change the agent keeps (`--commit-steer`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CommitSteer {
    /// The model's steering token.
    Model,
    /// The expert's lateral law towards the new lane.
    Reference,
}

impl CommitSteer {
    pub fn by_reference(self) -> bool {
        self == Self::Reference
    }
}
