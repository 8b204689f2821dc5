//! The vehicles around the ego in the road frame: which lanes a body
//! occupies and the nearest one ahead or behind in a lane, by bumper gap.
//! The expert's decision and the agent's prompt both read the vehicles
//! through these, so they see the same six neighbours.

use super::road::LANE_OVERLAP_M;
use crate::schema::ObjectLabel;

/// A body placed on the road relative to the ego.
pub trait RoadBody {
    /// Arc length ahead of the ego, centre to centre [m] (negative behind).
    fn ds(&self) -> f64;
    /// Lateral position from the lane-0 centre, positive to the left [m].
    fn d(&self) -> f64;
    /// Width across [m].
    fn width(&self) -> f64;
    /// Length along [m].
    fn length(&self) -> f64;
}

impl RoadBody for ObjectLabel {
    fn ds(&self) -> f64 {
        self.ds
    }
    fn d(&self) -> f64 {
        self.d
    }
    fn width(&self) -> f64 {
        self.w
    }
    fn length(&self) -> f64 {
        self.l
    }
}

/// Whether a body `width` wide at lateral position `d` occupies `lane` of a
/// road with lanes `lane_width` wide: it reaches more than
/// [`LANE_OVERLAP_M`] into it.
pub fn occupies(lane_width: f64, d: f64, width: f64, lane: usize) -> bool {
    0.5 * (lane_width + width) - (d - lane as f64 * lane_width).abs() > LANE_OVERLAP_M
}

/// The nearest body ahead (`ahead`) or behind that occupies `lane`, with
/// its bumper-to-bumper gap [m] to an ego `ego_length` long (positive on
/// both sides).
pub fn neighbour<T: RoadBody>(
    bodies: &[T],
    lane_width: f64,
    lane: usize,
    ahead: bool,
    ego_length: f64,
) -> Option<(&T, f64)> {
    bodies
        .iter()
        .filter(|b| (b.ds() >= 0.0) == ahead && occupies(lane_width, b.d(), b.width(), lane))
        .map(|b| (b, b.ds().abs() - 0.5 * (b.length() + ego_length)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Body(f64, f64, f64, f64);

    impl RoadBody for Body {
        fn ds(&self) -> f64 {
            self.0
        }
        fn d(&self) -> f64 {
            self.1
        }
        fn width(&self) -> f64 {
            self.2
        }
        fn length(&self) -> f64 {
            self.3
        }
    }

    #[test]
    fn the_nearest_body_in_a_lane_by_bumper_gap() {
        let bodies = [
            Body(30.0, 0.0, 1.8, 4.4),
            Body(20.0, 3.5, 1.8, 4.4),
            // Straddling lanes 0 and 1: in both.
            Body(25.0, 1.75, 1.8, 4.4),
            Body(-12.0, 0.1, 1.8, 5.0),
        ];
        let (b, gap) = neighbour(&bodies, 3.5, 0, true, 4.6).unwrap();
        assert_eq!(b.0, 25.0);
        assert!((gap - (25.0 - 4.5)).abs() < 1e-12);
        assert_eq!(neighbour(&bodies, 3.5, 1, true, 4.6).unwrap().0 .0, 20.0);
        let (b, gap) = neighbour(&bodies, 3.5, 0, false, 4.6).unwrap();
        assert_eq!((b.0, gap), (-12.0, 12.0 - 4.8));
        assert!(neighbour(&bodies, 3.5, 2, true, 4.6).is_none());
        // Reaching exactly 0.3 m into a lane does not occupy it.
        let edge = 0.5 * (3.5 + 1.8) - 0.3;
        assert!(!occupies(3.5, edge, 1.8, 0) && occupies(3.5, edge - 0.01, 1.8, 0));
    }
}
