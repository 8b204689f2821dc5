//! Hungarian matching of object queries to targets (DETR's matcher): the cost
//! of pairing query k with target j is
//!   cost_obj * (-p_k) + cost_l1 * sum_i w_i |a_k,i - a_j,i|,
//! and the assignment of minimum total cost is found with the Kuhn-Munkres
//! algorithm ([`bevpilot_core::assign`]).

pub use bevpilot_core::assign::assign;

/// Matching-cost weights.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatchCost {
    pub cost_obj: f32,
    pub cost_l1: f32,
}

/// Matches one image's queries (existence probabilities `probs` [q], attributes
/// `attrs` [q * A]) to its targets (`targets` [t * A]) with attribute weights
/// `w` [A]. Returns (target, query) pairs, one per target when t <= q.
pub fn match_image(probs: &[f32], attrs: &[f32], targets: &[f32], w: &[f32], cost: MatchCost) -> Vec<(usize, usize)> {
    let a = w.len();
    let (q, t) = (probs.len(), targets.len() / a);
    let mut c = vec![0.0f32; t * q];
    for j in 0..t {
        let tj = &targets[j * a..(j + 1) * a];
        for k in 0..q {
            let ak = &attrs[k * a..(k + 1) * a];
            let l1: f32 = (0..a).map(|i| w[i] * (ak[i] - tj[i]).abs()).sum();
            c[j * q + k] = cost.cost_l1 * l1 - cost.cost_obj * probs[k];
        }
    }
    assign(&c, t, q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_match_prefers_the_near_confident_query() {
        let w = [1.0, 1.0, 0.8, 0.8];
        let probs = [0.9, 0.1, 0.9];
        // Query 0 sits on target 0, query 2 on target 1, query 1 on target 0 but unsure.
        let attrs = [0.2, 0.2, 0.1, 0.1, 0.2, 0.21, 0.1, 0.1, 0.7, 0.7, 0.1, 0.1];
        let targets = [0.2, 0.2, 0.1, 0.1, 0.7, 0.7, 0.1, 0.1];
        let pairs = match_image(
            &probs,
            &attrs,
            &targets,
            &w,
            MatchCost {
                cost_obj: 1.0,
                cost_l1: 5.0,
            },
        );
        assert_eq!(pairs, vec![(0, 0), (1, 2)]);
    }
}
