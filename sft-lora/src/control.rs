//! Control tokens (study section 3.3). The answer to a scene is
//!
//!   <|m_MANEUVER|><|spd_BBB|><|str_BBB|> reason text<|end|>
//!
//! Target speed and steering are each discretised into `bins` fixed-width bins
//! (default 128): speed over [0, speed_max] m/s, steering over [-1, 1]; a bin
//! decodes to its centre, so the round trip error is at most half a bin.
//! The reason is the English sentence of the expert's reason code.

use dataset_gen::sim::expert::{ExpertControl, Maneuver, Reason};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

pub const END: &str = "<|end|>";

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpace {
    /// Bins per control.
    pub bins: usize,
    /// Upper end of the target-speed range [m/s].
    pub speed_max: f64,
}

impl Default for ControlSpace {
    fn default() -> Self {
        Self {
            bins: 128,
            speed_max: 40.0,
        }
    }
}

use bevpilot_core::config::variant_name as name;

pub fn maneuver_token(m: Maneuver) -> String {
    format!("<|m_{}|>", name(&m))
}

pub fn speed_token(bin: usize) -> String {
    format!("<|spd_{bin:03}|>")
}

pub fn steer_token(bin: usize) -> String {
    format!("<|str_{bin:03}|>")
}

/// A decoded answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    pub maneuver: Maneuver,
    pub speed_bin: usize,
    pub steer_bin: usize,
    pub reason: Reason,
}

impl ControlSpace {
    pub fn speed_width(&self) -> f64 {
        self.speed_max / self.bins as f64
    }

    pub fn steer_width(&self) -> f64 {
        2.0 / self.bins as f64
    }

    fn bin(&self, v: f64, lo: f64, width: f64) -> usize {
        (((v - lo) / width).floor().max(0.0) as usize).min(self.bins - 1)
    }

    pub fn speed_bin(&self, v: f64) -> usize {
        self.bin(v, 0.0, self.speed_width())
    }

    pub fn speed_value(&self, bin: usize) -> f64 {
        (bin as f64 + 0.5) * self.speed_width()
    }

    pub fn steer_bin(&self, s: f64) -> usize {
        self.bin(s, -1.0, self.steer_width())
    }

    pub fn steer_value(&self, bin: usize) -> f64 {
        -1.0 + (bin as f64 + 0.5) * self.steer_width()
    }

    /// Every special token the answers use, in a fixed order.
    pub fn special_tokens(&self) -> Vec<String> {
        let mut v: Vec<String> = Maneuver::ALL.iter().map(|&m| maneuver_token(m)).collect();
        v.extend((0..self.bins).map(speed_token));
        v.extend((0..self.bins).map(steer_token));
        v.push(END.into());
        v
    }

    /// The answer text of an expert decision.
    pub fn encode(&self, c: &ExpertControl) -> String {
        format!(
            "{}{}{} {}{END}",
            maneuver_token(c.maneuver),
            speed_token(self.speed_bin(c.target_speed)),
            steer_token(self.steer_bin(c.steer)),
            c.reason.text()
        )
    }

    /// Parses an answer text; the error says which part does not fit.
    pub fn parse(&self, text: &str) -> Result<Answer> {
        let bad = |what: &str| Error::Invalid(format!("answer `{text}`: {what}"));
        let rest = text.trim_start();
        let maneuver = Maneuver::ALL
            .iter()
            .copied()
            .find(|&m| rest.starts_with(&maneuver_token(m)))
            .ok_or_else(|| bad("expected a maneuver token first"))?;
        let rest = &rest[maneuver_token(maneuver).len()..];
        let number = |rest: &str, prefix: &str| -> Option<usize> {
            let body = rest.strip_prefix(prefix)?;
            let n: usize = body.get(..3)?.parse().ok()?;
            body[3..].starts_with("|>").then_some(n).filter(|&n| n < self.bins)
        };
        let speed_bin = number(rest, "<|spd_").ok_or_else(|| bad("expected a speed token second"))?;
        let rest = &rest[speed_token(speed_bin).len()..];
        let steer_bin = number(rest, "<|str_").ok_or_else(|| bad("expected a steering token third"))?;
        let rest = &rest[steer_token(steer_bin).len()..];
        let reason_text = rest
            .strip_suffix(END)
            .ok_or_else(|| bad("expected the end token last"))?
            .trim();
        let reason = Reason::ALL
            .iter()
            .copied()
            .find(|r| r.text() == reason_text)
            .ok_or_else(|| bad("unknown reason text"))?;
        Ok(Answer {
            maneuver,
            speed_bin,
            steer_bin,
            reason,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_error_is_at_most_half_a_bin() {
        let s = ControlSpace::default();
        for i in 0..=4000 {
            let v = s.speed_max * i as f64 / 4000.0;
            assert!(
                (s.speed_value(s.speed_bin(v)) - v).abs() <= 0.5 * s.speed_width() + 1e-12,
                "speed {v}"
            );
            let st = -1.0 + 2.0 * i as f64 / 4000.0;
            assert!(
                (s.steer_value(s.steer_bin(st)) - st).abs() <= 0.5 * s.steer_width() + 1e-12,
                "steer {st}"
            );
        }
        // Out-of-range values clamp to the end bins.
        assert_eq!(s.speed_bin(-3.0), 0);
        assert_eq!(s.speed_bin(99.0), s.bins - 1);
    }

    #[test]
    fn answers_encode_and_parse_back() {
        let s = ControlSpace::default();
        let c = ExpertControl {
            target_speed: 21.3,
            steer: -0.12,
            throttle: 0.0,
            brake: 0.0,
            maneuver: Maneuver::ChangeLeft,
            reason: Reason::LeftLaneFree,
        };
        let text = s.encode(&c);
        assert_eq!(text, "<|m_change_left|><|spd_068|><|str_056|> left lane is free<|end|>");
        let a = s.parse(&text).unwrap();
        assert_eq!((a.maneuver, a.reason), (c.maneuver, c.reason));
        assert!((s.speed_value(a.speed_bin) - c.target_speed).abs() <= 0.5 * s.speed_width());
        for bad in [
            "<|spd_068|>",
            "<|m_follow|><|spd_999|><|str_001|> x<|end|>",
            "<|m_follow|><|spd_001|><|str_001|> nonsense<|end|>",
        ] {
            assert!(s.parse(bad).is_err(), "{bad}");
        }
        assert_eq!(s.special_tokens().len(), 5 + 2 * 128 + 1);
    }
}
