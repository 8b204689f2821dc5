//! Hungarian matching of object queries to targets (DETR's matcher): the cost
//! of pairing query k with target j is
//!   cost_obj * (-p_k) + cost_l1 * sum_i w_i |a_k,i - a_j,i|,
//! and the assignment of minimum total cost is found with the Kuhn-Munkres
//! algorithm from `pathfinding`.

use pathfinding::kuhn_munkres::kuhn_munkres_min;
use pathfinding::matrix::Matrix;

/// Costs are scaled to integers for the exact solver; 1e6 keeps six decimals.
const SCALE: f64 = 1e6;

/// Minimum-cost one-to-one assignment on a row-major `rows x cols` cost
/// matrix. Returns (row, col) pairs: every row is matched when rows <= cols,
/// every column otherwise.
pub fn assign(cost: &[f32], rows: usize, cols: usize) -> Vec<(usize, usize)> {
    assert_eq!(
        cost.len(),
        rows * cols,
        "cost matrix is {} long, expected {rows} x {cols}",
        cost.len()
    );
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    let to_int = |c: f32| {
        let c = if c.is_finite() { c as f64 } else { 1e6 };
        (c.clamp(-1e6, 1e6) * SCALE).round() as i64
    };
    if rows <= cols {
        let m = Matrix::from_vec(rows, cols, cost.iter().map(|&c| to_int(c)).collect()).expect("shape checked");
        let (_, cols_of) = kuhn_munkres_min(&m);
        cols_of.into_iter().enumerate().collect()
    } else {
        let t: Vec<i64> = (0..cols * rows)
            .map(|i| to_int(cost[(i % rows) * cols + i / rows]))
            .collect();
        let m = Matrix::from_vec(cols, rows, t).expect("shape checked");
        let (_, rows_of) = kuhn_munkres_min(&m);
        let mut pairs: Vec<(usize, usize)> = rows_of.into_iter().enumerate().map(|(c, r)| (r, c)).collect();
        pairs.sort_unstable();
        pairs
    }
}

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

    fn total(cost: &[f32], cols: usize, pairs: &[(usize, usize)]) -> f32 {
        pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum()
    }

    #[test]
    fn square_matrix_finds_the_optimum_not_the_greedy_choice() {
        // Greedy on row 0 takes col 0 (1.0) and leaves row 1 with 10.0 (total 11);
        // the optimum is 2.0 + 2.0.
        let cost = [1.0, 2.0, 2.0, 10.0];
        let pairs = assign(&cost, 2, 2);
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
        assert!((total(&cost, 2, &pairs) - 4.0).abs() < 1e-6);
    }

    #[test]
    fn three_by_three_against_brute_force() {
        let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let pairs = assign(&cost, 3, 3);
        let perms = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
        let best = perms
            .iter()
            .map(|p| (0..3).map(|r| cost[r * 3 + p[r]]).sum::<f32>())
            .fold(f32::INFINITY, f32::min);
        assert!((total(&cost, 3, &pairs) - best).abs() < 1e-6);
        assert_eq!(best, 5.0);
    }

    #[test]
    fn more_rows_than_columns_matches_every_column() {
        // 3 targets, 2 queries: each query takes its cheapest distinct target.
        let cost = [0.1, 5.0, 5.0, 0.2, 0.3, 0.4];
        let pairs = assign(&cost, 3, 2);
        assert_eq!(pairs, vec![(0, 0), (1, 1)]);
    }

    #[test]
    fn empty_sides_give_no_pairs() {
        assert!(assign(&[], 0, 5).is_empty());
        assert!(assign(&[], 3, 0).is_empty());
    }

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
