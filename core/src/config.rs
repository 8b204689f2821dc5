//! Configurations as JSON: a preset's value with a file of overrides merged
//! in (objects key by key; unknown keys are errors), then checked; every
//! error names where the value came from and the field path
//! (`camera.height_m`), never a bare `(config)`.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{Error, IoContext, Result};

/// A value out of range: its field path and what was expected.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The same error found in `origin` (a file, or `command line`).
    pub fn at(self, origin: &str) -> Error {
        Error::Config {
            origin: origin.into(),
            field: self.field,
            message: self.message,
        }
    }

    /// The error with `prefix.` in front of its field path (a nested config).
    pub fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

/// `field message`, as `speed_gain must be a positive number, got 0`.
impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.field, self.message)
    }
}

/// A configuration that can check its own ranges.
pub trait Validate {
    fn validate(&self) -> Result<(), FieldError>;
}

/// Whether `x` is its type's default: a serde `skip_serializing_if` for an
/// option added with `#[serde(default)]`, so files written before it
/// existed stay byte for byte the same while it is left at its default.
pub fn is_default<T: Default + PartialEq>(x: &T) -> bool {
    *x == T::default()
}

/// 1 of a numeric type: the serde `default` of an option added at 1 (a
/// weight, a factor, a count), paired with [`is_one`].
pub fn one<T: From<u8>>() -> T {
    T::from(1)
}

/// Whether `x` is 1: the `skip_serializing_if` of an option whose default
/// is [`one`], so files written before it existed stay the same.
pub fn is_one<T: From<u8> + PartialEq>(x: &T) -> bool {
    *x == T::from(1)
}

/// Merges `patch` into `base`: objects key by key, anything else replaced.
pub fn merge(base: &mut serde_json::Value, patch: serde_json::Value) {
    match (base, patch) {
        (serde_json::Value::Object(b), serde_json::Value::Object(p)) => {
            for (k, v) in p {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Reads a JSON document; a syntax error names the file.
pub fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).at(path)?;
    serde_json::from_str(&text).map_err(|e| Error::Config {
        origin: path.display().to_string(),
        field: "(document)".into(),
        message: e.to_string(),
    })
}

/// Strict deserialization whose error names the field path.
pub fn from_value<T: DeserializeOwned>(value: serde_json::Value, origin: &str) -> Result<T> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let field = e.path().to_string();
        Error::Config {
            origin: origin.into(),
            field,
            message: e.into_inner().to_string(),
        }
    })
}

/// Reads a JSON file into `T`, errors naming the file and the field.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T> {
    from_value(read_json(path)?, &path.display().to_string())
}

/// `base` with the JSON value `patch` merged in (`null`: no overrides),
/// then validated; errors name `origin`.
pub fn merged<T: Serialize + DeserializeOwned + Validate>(
    base: &T,
    patch: serde_json::Value,
    origin: &str,
) -> Result<T> {
    let mut value = serde_json::to_value(base).expect("configs serialize");
    if !patch.is_null() {
        merge(&mut value, patch);
    }
    let cfg: T = from_value(value, origin)?;
    cfg.validate().map_err(|e| e.at(origin))?;
    Ok(cfg)
}

/// `base` with the overrides in the JSON file `path` (if any) merged in,
/// then validated.
pub fn with_overrides<T: Serialize + DeserializeOwned + Validate>(base: T, path: Option<&Path>) -> Result<T> {
    match path {
        Some(p) => merged(&base, read_json(p)?, &p.display().to_string()),
        None => {
            base.validate().map_err(|e| e.at("preset"))?;
            Ok(base)
        }
    }
}

/// The overrides that turn `base` into `value`: a JSON object holding only
/// what differs (objects compared key by key), `null` when nothing does.
/// Merging it into `base` gives `value` back.
pub fn diff(base: &serde_json::Value, value: &serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match (base, value) {
        (Value::Object(b), Value::Object(v)) => {
            let mut out = serde_json::Map::new();
            for (k, x) in v {
                match b.get(k) {
                    Some(y) if y == x => {}
                    Some(y) => {
                        let d = diff(y, x);
                        out.insert(k.clone(), if d.is_null() { x.clone() } else { d });
                    }
                    None => {
                        out.insert(k.clone(), x.clone());
                    }
                }
            }
            if out.is_empty() {
                Value::Null
            } else {
                Value::Object(out)
            }
        }
        (b, v) if b == v => Value::Null,
        (_, v) => v.clone(),
    }
}

/// The overrides of `value` over `base` (see [`diff`]).
pub fn overrides_of<T: Serialize>(base: &T, value: &T) -> serde_json::Value {
    diff(
        &serde_json::to_value(base).expect("configs serialize"),
        &serde_json::to_value(value).expect("configs serialize"),
    )
}

/// The serde name of a unit enum variant (`Density::High` -> `high`).
pub fn variant_name<T: Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_default()
}

/// The range a numeric setting must lie in, stated once for the command
/// line's parser and for the check of a record read back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    /// A finite number >= 0.
    NonNegative,
    /// A finite number > 0.
    Positive,
    /// A share, ratio or probability in [0, 1].
    Share,
}

impl Bound {
    pub fn holds(self, x: f64) -> bool {
        x.is_finite()
            && match self {
                Self::NonNegative => x >= 0.0,
                Self::Positive => x > 0.0,
                Self::Share => (0.0..=1.0).contains(&x),
            }
    }

    /// What a value must be, for error messages.
    pub fn expected(self) -> &'static str {
        match self {
            Self::NonNegative => "a non-negative number",
            Self::Positive => "a positive number",
            Self::Share => "in [0, 1]",
        }
    }

    fn message(self, x: f64) -> String {
        format!("must be {}, got {x}", self.expected())
    }

    /// An error naming `field` unless `x` lies in the range.
    pub fn check(self, field: &str, x: f64) -> Result<(), FieldError> {
        match self.holds(x) {
            true => Ok(()),
            false => Err(FieldError::new(field, self.message(x))),
        }
    }

    /// A command-line value: a number in the range, or what it must be.
    pub fn parse(self, s: &str) -> Result<f64, String> {
        match s.parse::<f64>() {
            Ok(x) if self.holds(x) => Ok(x),
            Ok(x) => Err(self.message(x)),
            Err(e) => Err(format!("not a number: {e}")),
        }
    }
}

/// Checks that a share, ratio or probability lies in `[0, 1]`.
pub fn check_unit(field: &str, v: f64) -> Result<(), FieldError> {
    Bound::Share.check(field, v)
}

/// Checks that a `[low, high]` range is finite and ordered with `low >= 0`.
pub fn check_range(field: &str, [lo, hi]: [f64; 2]) -> Result<(), FieldError> {
    if lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo <= hi {
        Ok(())
    } else {
        Err(FieldError::new(
            field,
            format!("must be a range [low, high] with 0 <= low <= high, got [{lo}, {hi}]"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;
    use serde_json::json;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        height_m: f64,
    }

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        seed: u64,
        camera: Inner,
    }

    impl Validate for Outer {
        fn validate(&self) -> Result<(), FieldError> {
            if self.camera.height_m > 0.0 {
                Ok(())
            } else {
                Err(FieldError::new("height_m", "must be positive").within("camera"))
            }
        }
    }

    fn base() -> Outer {
        Outer {
            seed: 1,
            camera: Inner { height_m: 20.0 },
        }
    }

    #[test]
    fn a_bound_checks_and_parses_the_same_range() {
        for (b, ok, bad) in [
            (Bound::NonNegative, [0.0, 6.0], [-0.1, f64::INFINITY]),
            (Bound::Positive, [1e-9, 1.4], [0.0, -1.0]),
            (Bound::Share, [0.0, 1.0], [1.01, f64::NAN]),
        ] {
            for x in ok {
                assert!(b.check("f", x).is_ok() && b.parse(&x.to_string()) == Ok(x), "{b:?} {x}");
            }
            for x in bad {
                let e = b.check("speed_gain", x).unwrap_err();
                assert_eq!(e.field, "speed_gain");
                assert!(e.message.contains(b.expected()), "{}", e.message);
                assert_eq!(b.parse(&x.to_string()), Err(e.message));
            }
        }
        assert!(Bound::Share.parse("half").unwrap_err().contains("not a number"));
    }

    #[test]
    fn overrides_merge_and_errors_name_the_field_path() {
        let cfg = merged(&base(), json!({"camera": {"height_m": 25.0}}), "o.json").unwrap();
        assert_eq!((cfg.seed, cfg.camera.height_m), (1, 25.0));
        let e = merged(&base(), json!({"camera": {"hieght_m": 3}}), "o.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("o.json") && e.contains("camera") && e.contains("hieght_m"),
            "{e}"
        );
        let e = merged(&base(), json!({"camera": {"height_m": "x"}}), "o.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("camera.height_m") && e.contains("invalid type"), "{e}");
        let e = merged(&base(), json!({"camera": {"height_m": -1.0}}), "o.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("field `camera.height_m`: must be positive"), "{e}");
    }

    #[test]
    fn diff_gives_the_overrides_back() {
        let b = base();
        let v = merged(&b, json!({"camera": {"height_m": 9.0}}), "x").unwrap();
        let d = overrides_of(&b, &v);
        assert_eq!(d, json!({"camera": {"height_m": 9.0}}));
        assert_eq!(merged(&b, d, "x").unwrap(), v);
        assert!(overrides_of(&b, &b).is_null());
    }
}
