//! The vehicles around the ego in the road frame: which lanes a body
//! occupies and the nearest one ahead or behind in a lane, by bumper gap.
//! The expert's decision and the agent's prompt both read the vehicles
//! through these, so they see the same neighbours.

use super::road::LANE_OVERLAP_M;
use crate::schema::ObjectLabel;

/// Where a body is on the road relative to the ego, and its size [m].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Body {
    /// Arc length ahead of the ego, centre to centre (negative behind).
    pub ds: f64,
    /// Lateral position from the lane-0 centre, positive to the left.
    pub d: f64,
    /// Width across and length along.
    pub w: f64,
    pub l: f64,
}

/// Anything placed on the road.
pub trait RoadBody {
    fn body(&self) -> Body;
}

impl Body {
    pub fn new(ds: f64, d: f64, w: f64, l: f64) -> Self {
        Self { ds, d, w, l }
    }
}

impl RoadBody for Body {
    fn body(&self) -> Body {
        *self
    }
}

impl RoadBody for ObjectLabel {
    fn body(&self) -> Body {
        Body::new(self.ds, self.d, self.w, self.l)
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
        .map(|x| (x, x.body()))
        .filter(|(_, b)| (b.ds >= 0.0) == ahead && occupies(lane_width, b.d, b.w, lane))
        .map(|(x, b)| (x, b.ds.abs() - 0.5 * (b.l + ego_length)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_body_in_a_lane_by_bumper_gap() {
        let bodies = [
            Body::new(30.0, 0.0, 1.8, 4.4),
            Body::new(20.0, 3.5, 1.8, 4.4),
            // Straddling lanes 0 and 1: in both.
            Body::new(25.0, 1.75, 1.8, 4.4),
            Body::new(-12.0, 0.1, 1.8, 5.0),
        ];
        let (b, gap) = neighbour(&bodies, 3.5, 0, true, 4.6).unwrap();
        assert_eq!(b.ds, 25.0);
        assert!((gap - (25.0 - 4.5)).abs() < 1e-12);
        assert_eq!(neighbour(&bodies, 3.5, 1, true, 4.6).unwrap().0.ds, 20.0);
        let (b, gap) = neighbour(&bodies, 3.5, 0, false, 4.6).unwrap();
        assert_eq!((b.ds, gap), (-12.0, 12.0 - 4.8));
        assert!(neighbour(&bodies, 3.5, 2, true, 4.6).is_none());
        // Reaching exactly 0.3 m into a lane does not occupy it.
        let edge = 0.5 * (3.5 + 1.8) - 0.3;
        assert!(!occupies(3.5, edge, 1.8, 0) && occupies(3.5, edge - 0.01, 1.8, 0));
    }
}
