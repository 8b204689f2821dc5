//! Contact detection with rapier2d: every vehicle is a kinematic body carrying a
//! box sensor; the narrow phase reports which boxes intersect after each step.

use rapier2d::prelude::*;

/// A zero-gravity rapier world of vehicle boxes.
pub struct Contacts {
    world: PhysicsWorld,
    bodies: Vec<(RigidBodyHandle, ColliderHandle)>,
}

impl Default for Contacts {
    fn default() -> Self {
        Self::new()
    }
}

impl Contacts {
    pub fn new() -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        Self {
            world,
            bodies: Vec::new(),
        }
    }

    /// Adds a box of length `l` along its heading and width `w` [m]; returns its slot.
    pub fn add(&mut self, l: f64, w: f64) -> usize {
        let body = self.world.insert_body(RigidBodyBuilder::kinematic_position_based());
        let collider = ColliderBuilder::cuboid(0.5 * l as Real, 0.5 * w as Real)
            .sensor(true)
            .active_collision_types(ActiveCollisionTypes::all())
            .build();
        let collider = self.world.insert_collider(collider, Some(body));
        self.bodies.push((body, collider));
        self.bodies.len() - 1
    }

    /// Moves box `slot` to world pose `(x, y, psi)` [m, m, rad].
    pub fn set_pose(&mut self, slot: usize, x: f64, y: f64, psi: f64) {
        let (body, _) = self.bodies[slot];
        let pose = Pose::new(Vector::new(x as Real, y as Real), psi as Real);
        self.world.bodies[body].set_position(pose, true);
    }

    /// Updates the narrow phase and returns every intersecting pair of slots,
    /// each as `(low, high)`, sorted.
    pub fn detect(&mut self) -> Vec<(usize, usize)> {
        self.world.detect_collisions(&(), &());
        let slot_of = |h: ColliderHandle| self.bodies.iter().position(|&(_, c)| c == h);
        let mut pairs: Vec<(usize, usize)> = self
            .world
            .narrow_phase
            .intersection_pairs()
            .filter(|&(_, _, hit)| hit)
            .filter_map(|(a, b, _)| {
                let (a, b) = (slot_of(a)?, slot_of(b)?);
                Some((a.min(b), a.max(b)))
            })
            .collect();
        pairs.sort_unstable();
        pairs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detects_overlap_of_kinematic_boxes() {
        let mut c = Contacts::new();
        let a = c.add(4.0, 2.0);
        let b = c.add(4.0, 2.0);
        c.set_pose(a, 0.0, 0.0, 0.0);
        c.set_pose(b, 10.0, 0.0, 0.0);
        assert!(c.detect().is_empty());
        c.set_pose(b, 3.9, 0.0, 0.0);
        assert_eq!(c.detect(), vec![(0, 1)]);
        // Rotated by 90 deg its half width (1 m) lies along x: at 3.05 m it starts at 2.05.
        c.set_pose(b, 3.05, 0.0, std::f64::consts::FRAC_PI_2);
        assert!(c.detect().is_empty());
        c.set_pose(b, 2.9, 0.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(c.detect(), vec![(0, 1)]);
    }
}
