//! The study's detection loss over Hungarian-matched query/target pairs:
//!   L = lambda_obj * L_obj + L_attr
//!   L_obj  = sum_k u_k BCE(p_k, y_k) / sum_k u_k,  u_k = pos_weight if matched else 1
//!   L_attr = 1/M sum_j || w (.) (a_hat_j - a_j) ||_1,  w = [1.0, 1.0, 0.8, 0.8]
//! With auxiliary losses on, every decoder layer is matched and scored and the
//! layer losses are summed (DETR).

use bevpilot_core::config::FieldError;
use burn::tensor::activation::{log_sigmoid, sigmoid};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::matcher::{match_image, MatchCost};
use crate::model::LayerOutput;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Weight of the existence term (study: 0.3).
    pub lambda_obj: f32,
    /// BCE weight of matched (positive) queries relative to unmatched ones.
    pub pos_weight: f32,
    /// L1 weights on (x, y, w, l [, sin, cos]).
    pub attr_weights: Vec<f32>,
    /// Add the loss of every intermediate decoder layer.
    pub aux_loss: bool,
    pub matching: MatchCost,
}

impl LossConfig {
    pub fn validate(&self, attr_dim: usize) -> Result<(), FieldError> {
        if self.attr_weights.len() != attr_dim {
            return Err(FieldError::new(
                "attr_weights",
                format!(
                    "has {} entries, the model predicts {attr_dim} attributes",
                    self.attr_weights.len()
                ),
            ));
        }
        if self.pos_weight.is_nan() || self.pos_weight <= 0.0 {
            return Err(FieldError::new("pos_weight", "must be positive"));
        }
        if self.lambda_obj.is_nan() || self.lambda_obj < 0.0 {
            return Err(FieldError::new("lambda_obj", "must not be negative"));
        }
        Ok(())
    }
}

/// Loss terms of one step, for logging.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LossParts {
    pub total: f64,
    pub obj: f64,
    pub attr: f64,
}

/// Loss of one decoder layer's outputs against per-image targets (flattened
/// normalised attribute vectors, A per object). Returns the loss tensor and
/// its (unweighted) terms as tensors.
pub fn layer_loss(out: &LayerOutput, targets: &[Vec<f32>], cfg: &LossConfig) -> (Tensor<1>, Tensor<1>) {
    let [b, q] = out.logits.dims();
    let a = cfg.attr_weights.len();
    let device = out.logits.device();
    let probs: Vec<f32> = sigmoid(out.logits.clone().detach())
        .into_data()
        .try_to_vec()
        .expect("f32 logits");
    let attrs: Vec<f32> = out
        .attrs
        .clone()
        .detach()
        .into_data()
        .try_to_vec()
        .expect("f32 attributes");
    let mut y = vec![0.0f32; b * q];
    let mut u = vec![1.0f32; b * q];
    let mut target = vec![0.0f32; b * q * a];
    let mut weight = vec![0.0f32; b * q * a];
    let mut matched = 0usize;
    for (i, t) in targets.iter().enumerate().take(b) {
        let pairs = match_image(
            &probs[i * q..(i + 1) * q],
            &attrs[i * q * a..(i + 1) * q * a],
            t,
            &cfg.attr_weights,
            cfg.matching,
        );
        for (j, k) in pairs {
            let qi = i * q + k;
            y[qi] = 1.0;
            u[qi] = cfg.pos_weight;
            target[qi * a..(qi + 1) * a].copy_from_slice(&t[j * a..(j + 1) * a]);
            weight[qi * a..(qi + 1) * a].copy_from_slice(&cfg.attr_weights);
            matched += 1;
        }
    }
    let u_sum: f32 = u.iter().sum();
    let tensor2 = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [b, q]), &device);
    let tensor3 = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [b, q, a]), &device);
    let (y, u) = (tensor2(y), tensor2(u));
    let x = out.logits.clone();
    // BCE with logits: -(y log sigmoid(x) + (1 - y) log sigmoid(-x)).
    let bce = (y.clone() * log_sigmoid(x.clone()) + (y.neg() + 1.0) * log_sigmoid(x.neg())).neg();
    let l_obj = (bce * u).sum() / u_sum;
    let l_attr = ((out.attrs.clone() - tensor3(target)).abs() * tensor3(weight)).sum() / matched.max(1) as f32;
    (l_obj, l_attr)
}

/// Total loss over the decoder layers (only the last without auxiliary
/// losses) and the last layer's terms.
pub fn detection_loss(outputs: &[LayerOutput], targets: &[Vec<f32>], cfg: &LossConfig) -> (Tensor<1>, [Tensor<1>; 2]) {
    let last = outputs.len() - 1;
    let layers: Vec<usize> = if cfg.aux_loss { (0..=last).collect() } else { vec![last] };
    let mut total: Option<Tensor<1>> = None;
    let mut parts = None;
    for i in layers {
        let (obj, attr) = layer_loss(&outputs[i], targets, cfg);
        let l = obj.clone() * cfg.lambda_obj + attr.clone();
        total = Some(match total {
            Some(t) => t + l,
            None => l,
        });
        if i == last {
            parts = Some([obj, attr]);
        }
    }
    (
        total.expect("at least one decoder layer"),
        parts.expect("last layer scored"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_query_example_matches_the_hand_computation() {
        let device = burn::tensor::Device::flex();
        // Query 0: p = 0.5, far from the target; query 1: p = sigmoid(2), near it.
        let out = LayerOutput {
            logits: Tensor::<1>::from_floats([0.0, 2.0], &device).reshape([1, 2]),
            attrs: Tensor::<1>::from_floats([0.5, 0.5, 0.1, 0.1, 0.2, 0.3, 0.1, 0.2], &device).reshape([1, 2, 4]),
        };
        let targets = vec![vec![0.2, 0.2, 0.1, 0.1]];
        let cfg = LossConfig {
            lambda_obj: 0.3,
            pos_weight: 2.0,
            attr_weights: vec![1.0, 1.0, 0.8, 0.8],
            aux_loss: false,
            matching: MatchCost {
                cost_obj: 1.0,
                cost_l1: 5.0,
            },
        };
        // Matching: query 0 costs 5 * 0.6 - 0.5 = 2.5, query 1 costs 5 * 0.18 - 0.881 = 0.019.
        let (total, [obj, attr]) = detection_loss(&[out], &targets, &cfg);
        let bce_neg = 2f64.ln(); // -ln(1 - 0.5)
        let bce_pos = (1.0 + (-2f64).exp()).ln(); // -ln(sigmoid(2))
        let want_obj = (1.0 * bce_neg + 2.0 * bce_pos) / 3.0;
        let want_attr = 1.0 * 0.1 + 0.8 * 0.1; // |0.3 - 0.2| on y, |0.2 - 0.1| on l
        let want_total = 0.3 * want_obj + want_attr;
        let got = |t: Tensor<1>| t.into_scalar::<f32>() as f64;
        assert!((got(obj) - want_obj).abs() < 1e-5);
        assert!((got(attr) - want_attr).abs() < 1e-5);
        assert!((got(total) - want_total).abs() < 1e-5);
    }

    #[test]
    fn auxiliary_losses_add_every_layer() {
        let device = burn::tensor::Device::flex();
        let layer = |l: f32| LayerOutput {
            logits: Tensor::<1>::from_floats([l, -l], &device).reshape([1, 2]),
            attrs: Tensor::<1>::from_floats([0.5, 0.5, 0.1, 0.1, 0.2, 0.2, 0.1, 0.1], &device).reshape([1, 2, 4]),
        };
        let targets = vec![vec![0.2, 0.2, 0.1, 0.1]];
        let mut cfg = LossConfig {
            lambda_obj: 0.3,
            pos_weight: 1.0,
            attr_weights: vec![1.0; 4],
            aux_loss: true,
            matching: MatchCost {
                cost_obj: 1.0,
                cost_l1: 5.0,
            },
        };
        let outs = [layer(1.0), layer(3.0)];
        let both = detection_loss(&outs, &targets, &cfg).0.into_scalar::<f32>();
        cfg.aux_loss = false;
        let last = detection_loss(&outs, &targets, &cfg).0.into_scalar::<f32>();
        let first = detection_loss(&outs[..1], &targets, &cfg).0.into_scalar::<f32>();
        assert!((both - (first + last)).abs() < 1e-6);
    }
}
