//! Minimum-cost one-to-one assignment (Hungarian / Kuhn-Munkres, from
//! `pathfinding`): DETR's matcher and the tracker both pair things with it.

use pathfinding::kuhn_munkres::kuhn_munkres_min;
use pathfinding::matrix::Matrix;

/// Costs are scaled to integers for the exact solver; 1e6 keeps six decimals.
const SCALE: f64 = 1e6;

/// Minimum-cost assignment on a row-major `rows x cols` cost matrix. Returns
/// (row, col) pairs: every row is matched when rows <= cols, every column
/// otherwise. Non-finite costs count as 1e6.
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
}
