//! The SFT objective (study section 3.4) over records encoded by
//! [`crate::chat`]: the model predicts every next token, the prompt masked out:
//!   L = L_ctrl + lambda * L_task
//!   L_ctrl = mean NLL of the answer's tokens (maneuver, controls, reason, end, eos)
//!   L_task = NLL of the maneuver token, the one that has to agree with the task
//! (lambda = 0.5 by default). Where a record carries soft targets (the
//! speed and steering bins, `AnswerLoss::control_sigma_bins`), the NLL at
//! that position is the cross-entropy -sum_j q_j log p_j against them.
//!
//! `sft_loss_with` can add an expected-value term on the speed token
//! (`MeanLoss`): L + mu * mean_i huber(E_p[v] - v_i), where E_p[v] is the
//! speed change the model's distribution over the speed bins stands for on
//! average (what the mean read-out decodes, `grammar::SpeedDecoding::Mean`)
//! and v_i the expert's. A cross-entropy scores a hard brake answered with
//! "hold" no worse than one answered with half the braking; this term
//! grows with the size of the miss, as the number-token loss of Zausinger
//! et al. (2025) does for digits.

use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};

pub use crate::chat::{Encoded, SoftTarget};

/// A padded batch: inputs [b, t] (padding id `pad`) and what the loss
/// reads at the n positions it scores (the answer's, wherever a mask is
/// non-zero): their flat indices row * t + position, targets and masks,
/// all [n]. Only those positions go through the output head: the prompt's
/// ~140 logits of 739 per record were computed, normalised and
/// differentiated to be multiplied by 0.
pub struct Batch {
    pub input: Tensor<2, Int>,
    /// Flat positions (row * t + position) of the scored predictions [n].
    pub rows: Tensor<1, Int>,
    pub target: Tensor<1, Int>,
    pub ctrl_mask: Tensor<1>,
    pub task_mask: Tensor<1>,
    /// Soft targets: (index into `rows`, (token, probability) pairs).
    pub soft: Vec<(usize, SoftTarget)>,
    /// The speed tokens' (index into `rows`, the expert's speed change [m/s]).
    pub speed: Vec<(usize, f32)>,
}

impl Batch {
    /// The scored rows of logits [b, t, V] computed at every position: [n, V].
    pub fn scored(&self, logits: Tensor<3>) -> Tensor<2> {
        let [b, t, v] = logits.dims();
        logits.reshape([b * t, v]).select(0, self.rows.clone())
    }
}

/// The speed bins' token ids and the speed change each stands for [m/s].
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedBins {
    pub ids: Vec<u32>,
    pub values: Vec<f32>,
}

impl SpeedBins {
    /// `tk`'s speed bins.
    pub fn new(tk: &crate::tokenizer::TextTokenizer) -> Self {
        let speed = &tk.spec.speed;
        Self {
            ids: (0..speed.bins)
                .map(|b| tk.id(&crate::control::speed_token(b)))
                .collect(),
            values: (0..speed.bins).map(|b| speed.value(b) as f32).collect(),
        }
    }
}

/// The expected-value term on the speed token: its weight mu, the speed
/// bins, and the Huber loss's width [m/s] (quadratic inside it, linear
/// beyond).
#[derive(Debug, Clone, PartialEq)]
pub struct MeanLoss {
    pub weight: f64,
    pub bins: SpeedBins,
    pub huber: f32,
}

pub fn batch(items: &[Encoded], pad: u32, device: &Device) -> Batch {
    let b = items.len();
    let t = items.iter().map(|e| e.input.len()).max().unwrap_or(1);
    let mut input = vec![pad as i64; b * t];
    // (flat position, target, ctrl weight, task weight) of each scored one.
    let mut scored = Vec::new();
    // Flat position -> index into the scored ones, for soft and speed targets.
    let mut index = vec![usize::MAX; b * t];
    for (i, e) in items.iter().enumerate() {
        for (slot, &x) in input[i * t..].iter_mut().zip(&e.input) {
            *slot = x as i64;
        }
        let special: Vec<usize> = e.soft.iter().map(|s| s.0).chain(e.speed.map(|s| s.0)).collect();
        for k in 0..e.target.len() {
            if e.ctrl_mask[k] != 0.0 || e.task_mask[k] != 0.0 || special.contains(&k) {
                index[i * t + k] = scored.len();
                scored.push((i * t + k, e.target[k], e.ctrl_mask[k], e.task_mask[k]));
            }
        }
    }
    if scored.is_empty() {
        // Nothing to score: one zero-weight row keeps the tensors non-empty.
        scored.push((0, pad, 0.0, 0.0));
    }
    let n = scored.len();
    let index = &index;
    let ints = |v: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v, [n]), device);
    let floats = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [n]), device);
    Batch {
        input: Tensor::<2, Int>::from_data(TensorData::new(input, [b, t]), device),
        rows: ints(scored.iter().map(|s| s.0 as i64).collect()),
        target: ints(scored.iter().map(|s| s.1 as i64).collect()),
        ctrl_mask: floats(scored.iter().map(|s| s.2).collect()),
        task_mask: floats(scored.iter().map(|s| s.3).collect()),
        soft: items
            .iter()
            .enumerate()
            .flat_map(|(i, e)| e.soft.iter().map(move |(k, q)| (index[i * t + k], q.clone())))
            .collect(),
        speed: items
            .iter()
            .enumerate()
            .filter_map(|(i, e)| e.speed.map(|(k, v)| (index[i * t + k], v)))
            .collect(),
    }
}

/// The batch's soft targets gathered per scored row: token ids and
/// probabilities [n, k] (k the most pairs of any target; unused slots
/// weigh 0) and the [n] mask of the rows they replace. A training step
/// scores k of the vocabulary's V log-probabilities there, not V.
fn soft_targets(batch: &Batch, n: usize, device: &Device) -> (Tensor<2, Int>, Tensor<2>, Tensor<1>) {
    let k = batch
        .soft
        .iter()
        .map(|(_, pairs)| pairs.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let mut ids = vec![0i64; n * k];
    let mut q = vec![0.0f32; n * k];
    let mut at = vec![0.0f32; n];
    for (row, pairs) in &batch.soft {
        at[*row] = 1.0;
        for (j, &(token, p)) in pairs.iter().enumerate() {
            ids[row * k + j] = token as i64;
            q[row * k + j] = p;
        }
    }
    (
        Tensor::<2, Int>::from_data(TensorData::new(ids, [n, k]), device),
        Tensor::<2>::from_data(TensorData::new(q, [n, k]), device),
        Tensor::<1>::from_data(TensorData::new(at, [n]), device),
    )
}

/// (L, L_ctrl, L_task) of logits [n, V] at the batch's scored rows.
pub fn sft_loss(logits: Tensor<2>, batch: &Batch, lambda: f64) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    sft_loss_with(logits, batch, lambda, None)
}

/// The speed change [m/s] the distribution over the speed bins stands for
/// on average at each of the batch's speed tokens, and the expert's, both
/// [s] (None when the batch has none), from logits [n, V] at its scored rows.
fn expected_speed(logits: &Tensor<2>, batch: &Batch, m: &SpeedBins) -> Option<(Tensor<1>, Tensor<1>)> {
    if batch.speed.is_empty() {
        return None;
    }
    let device = logits.device();
    let s = batch.speed.len();
    let ints = |x: Vec<i64>| {
        let len = x.len();
        Tensor::<1, Int>::from_data(TensorData::new(x, [len]), &device)
    };
    let rows = ints(batch.speed.iter().map(|&(r, _)| r as i64).collect());
    let bins = ints(m.ids.iter().map(|&x| x as i64).collect());
    let z = logits.clone().select(0, rows).select(1, bins); // [s, bins]
    let values = Tensor::<1>::from_data(TensorData::new(m.values.clone(), [m.values.len()]), &device);
    let expected = (softmax(z, 1) * values.unsqueeze::<2>()).sum_dim(1).reshape([s]); // [s] m/s
    let truth = Tensor::<1>::from_data(
        TensorData::new(batch.speed.iter().map(|x| x.1).collect::<Vec<_>>(), [s]),
        &device,
    );
    Some((expected, truth))
}

/// The (mean read-out, expert) speed change [m/s] at each of the batch's
/// speed tokens, in the batch's order. The speed token is the answer's
/// first, so these logits are the ones generation decodes it from.
pub fn speed_readout(logits: &Tensor<2>, batch: &Batch, m: &SpeedBins) -> Vec<(f64, f64)> {
    let Some((expected, truth)) = expected_speed(logits, batch, m) else {
        return Vec::new();
    };
    let floats = |x: Tensor<1>| x.into_data().iter::<f32>().collect::<Vec<_>>();
    floats(expected)
        .into_iter()
        .zip(floats(truth))
        .map(|(a, e)| (a as f64, e as f64))
        .collect()
}

/// The mean Huber loss of the expected speed change at the batch's speed
/// tokens (None when it has none).
fn mean_speed_loss(logits: &Tensor<2>, batch: &Batch, m: &MeanLoss) -> Option<Tensor<1>> {
    let (expected, truth) = expected_speed(logits, batch, &m.bins)?;
    let miss = (expected - truth).abs();
    // Huber: h (|e| - h / 2) with h = min(|e|, delta).
    let h = miss.clone().clamp_max(m.huber);
    Some((h.clone() * (miss - h.mul_scalar(0.5))).mean())
}

/// `sft_loss`, with the expected-value term on the speed token when
/// `mean` is given.
pub fn sft_loss_with(
    logits: Tensor<2>,
    batch: &Batch,
    lambda: f64,
    mean: Option<&MeanLoss>,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let value_term = mean.and_then(|m| Some(mean_speed_loss(&logits, batch, m)?.mul_scalar(m.weight)));
    let [n, _] = logits.dims();
    let device = logits.device();
    let logp = log_softmax(logits, 1); // [n, V]
    let mut nll = logp
        .clone()
        .gather(1, batch.target.clone().reshape([n, 1]))
        .reshape([n])
        .neg(); // [n]
    if !batch.soft.is_empty() {
        let (ids, q, at) = soft_targets(batch, n, &device);
        let soft_nll = (logp.gather(1, ids) * q).sum_dim(1).reshape([n]).neg(); // [n], 0 off the soft rows
        nll = nll * at.neg().add_scalar(1.0) + soft_nll;
    }
    let masked = |m: &Tensor<1>| (nll.clone() * m.clone()).sum() / m.clone().sum().clamp_min(1.0);
    let l_ctrl = masked(&batch.ctrl_mask);
    let l_task = masked(&batch.task_mask);
    let mut total = l_ctrl.clone() + l_task.clone().mul_scalar(lambda);
    if let Some(v) = value_term {
        total = total + v;
    }
    (total, l_ctrl, l_task)
}

#[cfg(test)]
mod tests {
    use super::*;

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
            soft: Vec::new(),
            speed: None,
        }];
        let b = batch(&items, 0, &device);
        let (total, ctrl, task) = sft_loss(b.scored(logits), &b, 0.5);
        let nll1 = (1.0 + (-2f64).exp()).ln(); // -log softmax([2, 0])[0]
        let nll2 = (1.0 + (-1f64).exp()).ln(); // -log softmax([0, 1])[1]
        let want_ctrl = (nll1 + nll2) / 2.0;
        let got = |x: Tensor<1>| x.into_scalar::<f32>() as f64;
        assert!((got(ctrl) - want_ctrl).abs() < 1e-6);
        assert!((got(task) - nll1).abs() < 1e-6);
        assert!((got(total) - (want_ctrl + 0.5 * nll1)).abs() < 1e-6);
    }

    #[test]
    fn a_soft_target_scores_the_cross_entropy_and_a_one_hot_one_the_nll() {
        let device = Device::flex();
        // Two predictions over a vocabulary of 3; the second is soft.
        let logits = Tensor::<1>::from_floats([1.0, 0.0, 0.0, 0.0, 2.0, 1.0], &device).reshape([1, 2, 3]);
        let one_hot = Encoded {
            input: vec![0, 0],
            target: vec![0, 1],
            ctrl_mask: vec![1.0, 1.0],
            task_mask: vec![0.0, 0.0],
            soft: Vec::new(),
            speed: None,
        };
        let soft = Encoded {
            soft: vec![(1, vec![(1, 0.75), (2, 0.25)])],
            ..one_hot.clone()
        };
        let lse = |x: [f64; 3]| x.iter().map(|v| v.exp()).sum::<f64>().ln();
        let nll0 = lse([1.0, 0.0, 0.0]) - 1.0;
        let z1 = lse([0.0, 2.0, 1.0]);
        let got = |e: &Encoded| {
            let b = batch(std::slice::from_ref(e), 0, &device);
            let (_, ctrl, _) = sft_loss(b.scored(logits.clone()), &b, 0.0);
            ctrl.into_scalar::<f32>() as f64
        };
        assert!((got(&one_hot) - (nll0 + (z1 - 2.0)) / 2.0).abs() < 1e-6);
        let ce = 0.75 * (z1 - 2.0) + 0.25 * (z1 - 1.0);
        assert!((got(&soft) - (nll0 + ce) / 2.0).abs() < 1e-6);
    }

    #[test]
    fn the_mean_term_is_the_huber_loss_of_the_expected_speed_change() {
        let device = Device::flex();
        // One position over a vocabulary of 4; tokens 1-3 are bins of -2, 0 and
        // 2 m/s, with probabilities 0.2, 0.3, 0.5 among them (token 0 outside).
        let logits = Tensor::<1>::from_floats([5.0, 0.2f32.ln(), 0.3f32.ln(), 0.5f32.ln()], &device).reshape([1, 1, 4]);
        let m = MeanLoss {
            weight: 2.0,
            bins: SpeedBins {
                ids: vec![1, 2, 3],
                values: vec![-2.0, 0.0, 2.0],
            },
            huber: 1.0,
        };
        let at = |truth: f32| Encoded {
            input: vec![0],
            target: vec![3],
            ctrl_mask: vec![0.0],
            task_mask: vec![0.0],
            soft: Vec::new(),
            speed: Some((0, truth)),
        };
        let total = |e: &Encoded, m: Option<&MeanLoss>| {
            let b = batch(std::slice::from_ref(e), 0, &device);
            let (l, _, _) = sft_loss_with(b.scored(logits.clone()), &b, 0.5, m);
            l.into_scalar::<f32>() as f64
        };
        // E = 0.6 m/s. A miss of 1.6 m/s is in the linear part: 1.6 - 0.5.
        assert!((total(&at(-1.0), Some(&m)) - 2.0 * 1.1).abs() < 1e-5);
        // A miss of 0.4 m/s in the quadratic part: 0.4^2 / 2.
        assert!((total(&at(0.2), Some(&m)) - 2.0 * 0.08).abs() < 1e-5);
        // Its gradient moves the expectation towards the expert's value: with
        // the truth at -1 m/s, lowering the 2 m/s bin's logit lowers the loss.
        let ad = device.clone().autodiff();
        let z = Tensor::<1>::from_floats([5.0, 0.2f32.ln(), 0.3f32.ln(), 0.5f32.ln()], &ad)
            .reshape([1, 4])
            .require_grad();
        let (l, _, _) = sft_loss_with(z.clone(), &batch(&[at(-1.0)], 0, &ad), 0.5, Some(&m));
        let g = z.grad(&l.backward()).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert!(g[3] > 0.0 && g[1] < 0.0 && g[0] == 0.0, "{g:?}");
        // The read-out is that expectation (0.6 m/s) beside the expert's value.
        let b = batch(&[at(-1.0)], 0, &device);
        let r = speed_readout(&b.scored(logits.clone()), &b, &m.bins);
        assert_eq!(r.len(), 1);
        assert!((r[0].0 - 0.6).abs() < 1e-5 && r[0].1 == -1.0, "{r:?}");
        // Without the term, or without a speed target, the loss is the plain one.
        assert_eq!(total(&at(-1.0), None), 0.0);
        assert_eq!(
            total(
                &Encoded {
                    speed: None,
                    ..at(-1.0)
                },
                Some(&m)
            ),
            0.0
        );
    }
}
