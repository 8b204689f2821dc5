//! The chat encoding of a record, burn-free so the runtime shares it:
//!
//!   <|bos|><|system|>SYSTEM<|user|>PROMPT<|assistant|>ANSWER<|eos|>
//!
//! [`prompt_ids`] is what generation starts from; [`encode`] adds the answer
//! with the next-token targets and the loss masks SFT uses.

use crate::control::{speed_token, steer_token, CONTROL_TOKENS, MANEUVER_AT, SPEED_AT, STEER_AT};
use crate::error::Result;
use crate::sftdata::SftRecord;
use crate::tokenizer::{TextTokenizer, ASSISTANT, BOS, EOS, SYSTEM, USER};

/// One encoded record: inputs, next-token targets and the two loss masks,
/// all of the same length.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    pub input: Vec<u32>,
    pub target: Vec<u32>,
    /// The weight of each target in L_ctrl: 0 in the prompt, 1 on answer
    /// tokens, the control weight on the speed and steering tokens.
    pub ctrl_mask: Vec<f32>,
    /// 1 where the target is the maneuver token.
    pub task_mask: Vec<f32>,
    /// Soft targets replacing the one-hot ones at some positions: (target
    /// index, (token, probability) pairs); empty for one-hot targets.
    pub soft: Vec<(usize, SoftTarget)>,
    /// The speed token's target index and the expert's speed change there
    /// [m/s] (`ControlSpec::speed_residual`, within the axis' range), for
    /// the expected-value loss (`crate::sft::MeanLoss`); None outside SFT.
    pub speed: Option<(usize, f32)>,
}

/// A soft target: (token, probability) pairs summing to 1.
pub type SoftTarget = Vec<(u32, f32)>;

/// How the answer's tokens are scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnswerLoss {
    /// The reason text's tokens are answer tokens in the loss (else only
    /// the three control tokens, the end and the eos are, as the study
    /// leaves the reason out).
    pub reason: bool,
    /// The weight of the speed and steering tokens against the other
    /// answer tokens.
    pub control_weight: f32,
    /// Width [bins] of the speed and steering tokens' soft targets
    /// (`Axis::soft_bins`); 0: one-hot.
    pub control_sigma_bins: f64,
}

impl Default for AnswerLoss {
    fn default() -> Self {
        Self {
            reason: true,
            control_weight: 1.0,
            control_sigma_bins: 0.0,
        }
    }
}

/// The prompt of a chat record as the model sees it, up to and including
/// `<|assistant|>`: what generation starts from.
pub fn prompt_ids(tk: &TextTokenizer, system: &str, user: &str) -> Result<Vec<u32>> {
    let mut ids = vec![tk.id(BOS), tk.id(SYSTEM)];
    ids.extend(tk.encode(system)?);
    ids.push(tk.id(USER));
    ids.extend(tk.encode(user)?);
    ids.push(tk.id(ASSISTANT));
    Ok(ids)
}

/// Encodes a chat record; the prompt part is everything up to `<|assistant|>`.
pub fn encode(tk: &TextTokenizer, rec: &SftRecord) -> Result<Encoded> {
    encode_with(tk, rec, &AnswerLoss::default())
}

/// Encodes a chat record, its answer scored as `how` says.
pub fn encode_with(tk: &TextTokenizer, rec: &SftRecord, how: &AnswerLoss) -> Result<Encoded> {
    let AnswerLoss {
        reason,
        control_weight,
        control_sigma_bins,
    } = *how;
    let mut ids = prompt_ids(tk, &rec.messages[0].content, &rec.messages[1].content)?;
    let answer_start = ids.len();
    let answer = tk.encode(&rec.messages[2].content)?;
    // The three control tokens come first, the end token last.
    let reason_span = answer_start + CONTROL_TOKENS..answer_start + answer.len().saturating_sub(1);
    ids.extend(answer);
    ids.push(tk.id(EOS));
    let n = ids.len() - 1;
    // Target k is ids[k + 1]: answer tokens are targets from answer_start - 1 on.
    let scored = |p: usize| p >= answer_start && (reason || !reason_span.contains(&p));
    let controls = [answer_start + SPEED_AT, answer_start + STEER_AT];
    let ctrl_mask = (0..n)
        .map(|k| match k + 1 {
            p if controls.contains(&p) => control_weight,
            p if scored(p) => 1.0,
            _ => 0.0,
        })
        .collect();
    let maneuver = answer_start + MANEUVER_AT;
    let task_mask = (0..n).map(|k| if k + 1 == maneuver { 1.0 } else { 0.0 }).collect();
    let soft = if control_sigma_bins > 0.0 {
        let [speed, steer] = tk
            .spec
            .soft_targets(&rec.control, &rec.scene.ego, &rec.scene.road, control_sigma_bins);
        let ids = |bins: Vec<(usize, f32)>, token: fn(usize) -> String| -> SoftTarget {
            bins.into_iter().map(|(b, q)| (tk.id(&token(b)), q)).collect()
        };
        vec![
            (controls[0] - 1, ids(speed, speed_token)),
            (controls[1] - 1, ids(steer, steer_token)),
        ]
    } else {
        Vec::new()
    };
    let range = tk.spec.speed.range;
    let change = tk.spec.speed_residual(rec.control.target_speed, &rec.scene.ego);
    Ok(Encoded {
        input: ids[..n].to_vec(),
        target: ids[1..].to_vec(),
        ctrl_mask,
        task_mask,
        soft,
        speed: Some((controls[0] - 1, change.clamp(-range, range) as f32)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControlSpec;
    use crate::sftdata::Message;

    #[test]
    fn encoding_masks_the_prompt_and_marks_the_maneuver() {
        let space = ControlSpec::default();
        let text = ["scene v1 task: follow ego: speed 20.0", "following the lead vehicle"];
        let tk = TextTokenizer::train(text.iter().cycle().take(50), 400, &space).unwrap();
        let answer = "<|spd_064|><|m_follow|><|str_064|> following the lead vehicle<|end|>";
        let msg = |role: &str, content: &str| Message {
            role: role.into(),
            content: content.into(),
        };
        let rec: SftRecord = serde_json::from_value(serde_json::json!({
            "messages": [msg("system", "sys"), msg("user", "scene v1 task: follow"), msg("assistant", answer)],
            "episode": 0, "step": 0, "scenario": "car_following", "source": "gt", "input": "bev", "prompt_version": 1,
            "scene": {"task": "follow", "ego": {"speed": 20.0, "set_speed": 25.0, "accel": 0.0, "lateral_offset": 0.0, "lane": 1,
                "heading": 0.0, "x": 0.0, "y": 0.0, "psi": 0.0, "s": 0.0, "d": 0.0},
                "road": {"lanes": 3, "lane_width": 3.5, "curvature": 0.0}, "agents": []},
            "control": {"target_speed": 20.0, "steer": 0.0, "throttle": 0.0, "brake": 0.0,
                "maneuver": "follow", "reason": "following_lead"}
        }))
        .unwrap();
        let e = encode(&tk, &rec).unwrap();
        assert_eq!(e.input.len(), e.target.len());
        assert_eq!(e.input[1..], e.target[..e.target.len() - 1]);
        let k = e.task_mask.iter().position(|&m| m == 1.0).unwrap();
        assert_eq!(e.target[k], tk.id("<|m_follow|>"));
        assert_eq!(e.input[k], tk.id("<|spd_064|>"));
        assert_eq!(e.input[k - 1], tk.id(ASSISTANT));
        let answer_ids = tk.encode(answer).unwrap().len() + 1; // + eos
        assert_eq!(e.ctrl_mask.iter().filter(|&&m| m == 1.0).count(), answer_ids);
        assert_eq!(*e.target.last().unwrap(), tk.id(EOS));
        let with = |how: AnswerLoss| encode_with(&tk, &rec, &how).unwrap();
        // Weighted: the speed and steering targets, either side of the maneuver's.
        let w = with(AnswerLoss {
            control_weight: 3.0,
            ..AnswerLoss::default()
        });
        let heavy: Vec<usize> = (0..w.ctrl_mask.len()).filter(|&i| w.ctrl_mask[i] == 3.0).collect();
        assert_eq!(heavy, vec![k - 1, k + 1]);
        assert_eq!(
            (w.target[k - 1], w.target[k + 1]),
            (tk.id("<|spd_064|>"), tk.id("<|str_064|>"))
        );
        assert!(w.soft.is_empty());
        // Soft: the speed and steering targets, each a bump on its bin.
        let soft = with(AnswerLoss {
            control_sigma_bins: 2.0,
            ..AnswerLoss::default()
        });
        assert_eq!(soft.soft.iter().map(|s| s.0).collect::<Vec<_>>(), vec![k - 1, k + 1]);
        // The record's control holds the speed and steers 0: the bins on 0.
        let centres = [speed_token(space.speed.bins / 2), steer_token(space.steer.bins / 2)];
        for ((_, pairs), centre) in soft.soft.iter().zip(centres) {
            let peak = pairs.iter().max_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0;
            assert_eq!(peak, tk.id(&centre));
        }
    }
}
