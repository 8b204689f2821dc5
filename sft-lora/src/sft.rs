//! The SFT objective (study section 3.4) and the chat encoding it reads.
//!
//! A record is encoded as
//!   <|bos|><|system|>SYSTEM<|user|>PROMPT<|assistant|>ANSWER<|eos|>
//! and the model predicts every next token. The prompt is masked out:
//!   L = L_ctrl + lambda * L_task
//!   L_ctrl = mean NLL of the answer's tokens (maneuver, controls, reason, end, eos)
//!   L_task = NLL of the maneuver token, the one that has to agree with the task
//! (lambda = 0.5 by default).

use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::Result;
use crate::sftdata::SftRecord;
use crate::tokenizer::{TextTokenizer, ASSISTANT, BOS, EOS, SYSTEM, USER};

/// One encoded record: inputs, next-token targets and the two loss masks,
/// all of the same length.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    pub input: Vec<u32>,
    pub target: Vec<u32>,
    /// 1 where the target is an answer token.
    pub ctrl_mask: Vec<f32>,
    /// 1 where the target is the maneuver token.
    pub task_mask: Vec<f32>,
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
    let mut ids = prompt_ids(tk, &rec.messages[0].content, &rec.messages[1].content)?;
    let answer_start = ids.len();
    ids.extend(tk.encode(&rec.messages[2].content)?);
    ids.push(tk.id(EOS));
    let n = ids.len() - 1;
    // Target k is ids[k + 1]: answer tokens are targets from answer_start - 1 on.
    let ctrl_mask = (0..n).map(|k| if k + 1 >= answer_start { 1.0 } else { 0.0 }).collect();
    let task_mask = (0..n).map(|k| if k + 1 == answer_start { 1.0 } else { 0.0 }).collect();
    Ok(Encoded {
        input: ids[..n].to_vec(),
        target: ids[1..].to_vec(),
        ctrl_mask,
        task_mask,
    })
}

/// A padded batch: inputs and targets [b, t] (padding id `pad`), masks [b, t].
pub struct Batch {
    pub input: Tensor<2, Int>,
    pub target: Tensor<2, Int>,
    pub ctrl_mask: Tensor<2>,
    pub task_mask: Tensor<2>,
}

pub fn batch(items: &[Encoded], pad: u32, device: &Device) -> Batch {
    let b = items.len();
    let t = items.iter().map(|e| e.input.len()).max().unwrap_or(1);
    let ints = |f: &dyn Fn(&Encoded) -> &Vec<u32>| {
        let mut v = vec![pad as i64; b * t];
        for (i, e) in items.iter().enumerate() {
            for (k, &x) in f(e).iter().enumerate() {
                v[i * t + k] = x as i64;
            }
        }
        Tensor::<2, Int>::from_data(TensorData::new(v, [b, t]), device)
    };
    let floats = |f: &dyn Fn(&Encoded) -> &Vec<f32>| {
        let mut v = vec![0.0f32; b * t];
        for (i, e) in items.iter().enumerate() {
            v[i * t..i * t + f(e).len()].copy_from_slice(f(e));
        }
        Tensor::<2>::from_data(TensorData::new(v, [b, t]), device)
    };
    Batch {
        input: ints(&|e| &e.input),
        target: ints(&|e| &e.target),
        ctrl_mask: floats(&|e| &e.ctrl_mask),
        task_mask: floats(&|e| &e.task_mask),
    }
}

/// (L, L_ctrl, L_task) of logits [b, t, V] against a batch.
pub fn sft_loss(logits: Tensor<3>, batch: &Batch, lambda: f64) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let [b, t, _] = logits.dims();
    let logp = log_softmax(logits, 2); // [b, t, V]
    let nll = logp
        .gather(2, batch.target.clone().reshape([b, t, 1]))
        .reshape([b, t])
        .neg(); // [b, t]
    let masked = |m: &Tensor<2>| (nll.clone() * m.clone()).sum() / m.clone().sum().clamp_min(1.0);
    let l_ctrl = masked(&batch.ctrl_mask);
    let l_task = masked(&batch.task_mask);
    (l_ctrl.clone() + l_task.clone().mul_scalar(lambda), l_ctrl, l_task)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControlSpace;
    use crate::sftdata::Message;

    #[test]
    fn encoding_masks_the_prompt_and_marks_the_maneuver() {
        let space = ControlSpace::default();
        let text = ["scene v1 task: follow ego: speed 20.0", "following the lead vehicle"];
        let tk = TextTokenizer::train(text.iter().cycle().take(50), 400, &space).unwrap();
        let answer = "<|m_follow|><|spd_064|><|str_064|> following the lead vehicle<|end|>";
        let msg = |role: &str, content: &str| Message {
            role: role.into(),
            content: content.into(),
        };
        let rec: SftRecord = serde_json::from_value(serde_json::json!({
            "messages": [msg("system", "sys"), msg("user", "scene v1 task: follow"), msg("assistant", answer)],
            "episode": 0, "step": 0, "source": "gt", "input": "bev", "prompt_version": 1,
            "scene": {"task": "follow", "ego": {"speed": 20.0, "accel": 0.0, "lateral_offset": 0.0, "lane": 1,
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
        assert_eq!(e.input[k], tk.id(ASSISTANT));
        let answer_ids = tk.encode(answer).unwrap().len() + 1; // + eos
        assert_eq!(e.ctrl_mask.iter().filter(|&&m| m == 1.0).count(), answer_ids);
        assert_eq!(*e.target.last().unwrap(), tk.id(EOS));
    }

    #[test]
    fn loss_matches_a_hand_computation() {
        let device = Device::flex();
        // One sequence of 3 predictions over a vocabulary of 2.
        let logits = Tensor::<1>::from_floats([0.0, 0.0, 2.0, 0.0, 0.0, 1.0], &device).reshape([1, 3, 2]);
        let items = [Encoded {
            input: vec![0, 0, 0],
            target: vec![1, 0, 1],
            ctrl_mask: vec![0.0, 1.0, 1.0],
            task_mask: vec![0.0, 1.0, 0.0],
        }];
        let b = batch(&items, 0, &device);
        let (total, ctrl, task) = sft_loss(logits, &b, 0.5);
        let nll1 = (1.0 + (-2f64).exp()).ln(); // -log softmax([2, 0])[0]
        let nll2 = (1.0 + (-1f64).exp()).ln(); // -log softmax([0, 1])[1]
        let want_ctrl = (nll1 + nll2) / 2.0;
        let got = |x: Tensor<1>| x.into_scalar::<f32>() as f64;
        assert!((got(ctrl) - want_ctrl).abs() < 1e-6);
        assert!((got(task) - nll1).abs() < 1e-6);
        assert!((got(total) - (want_ctrl + 0.5 * nll1)).abs() < 1e-6);
    }
}
