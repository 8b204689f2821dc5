//! Kinematic bicycle model with actuator limits.

use serde::{Deserialize, Serialize};

/// Static properties of one vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleParams {
    /// Body length [m].
    pub length: f64,
    /// Body width [m].
    pub width: f64,
    /// Distance between the axles [m]; the reference point is midway.
    pub wheelbase: f64,
    /// Largest front-wheel angle [rad]; steering 1.0 maps to it.
    pub max_steer: f64,
    /// Largest acceleration [m/s^2].
    pub max_accel: f64,
    /// Largest deceleration, positive [m/s^2].
    pub max_decel: f64,
    /// Largest rate of change of acceleration [m/s^3].
    pub max_jerk: f64,
    /// Body colour (sRGB).
    pub color: [u8; 3],
}

impl VehicleParams {
    /// The ego car: a car with a stronger engine and brakes, painted light grey.
    pub fn ego() -> Self {
        Self {
            max_accel: 3.5,
            max_decel: 9.0,
            ..Self::car([235, 235, 235])
        }
    }

    pub fn car(color: [u8; 3]) -> Self {
        Self {
            length: 4.6,
            width: 1.9,
            wheelbase: 2.8,
            max_steer: 0.6,
            max_accel: 3.5,
            max_decel: 9.0,
            max_jerk: 30.0,
            color,
        }
    }
}

/// Dynamic state: world pose and motion.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VehicleState {
    /// World position of the body centre [m].
    pub x: f64,
    pub y: f64,
    /// World heading, counter-clockwise from +x [rad].
    pub psi: f64,
    /// Speed along the heading [m/s], never negative.
    pub v: f64,
    /// Longitudinal acceleration applied in the last step [m/s^2].
    pub a: f64,
    /// Front-wheel angle applied in the last step [rad].
    pub delta: f64,
}

impl VehicleState {
    /// Advances by `dt` [s] with commanded acceleration [m/s^2] and front-wheel
    /// angle [rad], after clamping both to the vehicle's limits.
    pub fn step(&mut self, p: &VehicleParams, accel: f64, delta: f64, dt: f64) {
        let target = accel.clamp(-p.max_decel, p.max_accel);
        let max_da = p.max_jerk * dt;
        let mut a = self.a + (target - self.a).clamp(-max_da, max_da);
        if self.v <= 0.0 && a < 0.0 {
            a = 0.0;
        }
        self.delta = delta.clamp(-p.max_steer, p.max_steer);
        let v_new = (self.v + a * dt).max(0.0);
        // Effective acceleration (a stop clips it).
        self.a = (v_new - self.v) / dt;
        let v_mid = 0.5 * (self.v + v_new);
        // Slip angle at the body centre (lf = lr = wheelbase / 2).
        let beta = (0.5 * self.delta.tan()).atan();
        self.x += v_mid * (self.psi + beta).cos() * dt;
        self.y += v_mid * (self.psi + beta).sin() * dt;
        self.psi += v_mid * beta.cos() * self.delta.tan() / p.wheelbase * dt;
        self.v = v_new;
    }

    /// World velocity [m/s].
    pub fn velocity(&self) -> (f64, f64) {
        (self.v * self.psi.cos(), self.v * self.psi.sin())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_steer_drives_a_circle_of_the_bicycle_radius() {
        let p = VehicleParams::car([0, 0, 0]);
        let mut s = VehicleState {
            v: 10.0,
            ..Default::default()
        };
        let delta = 0.1;
        let dt = 0.001;
        let n = 20_000;
        for _ in 0..n {
            s.step(&p, 0.0, delta, dt);
        }
        let beta = (0.5f64 * delta.tan()).atan();
        let yaw_rate = 10.0 * beta.cos() * delta.tan() / p.wheelbase;
        assert!((s.psi - yaw_rate * n as f64 * dt).abs() < 1e-9);
        assert!((s.v - 10.0).abs() < 1e-12);
    }

    #[test]
    fn limits_and_stop() {
        let p = VehicleParams::car([0, 0, 0]);
        let mut s = VehicleState {
            v: 1.0,
            ..Default::default()
        };
        for _ in 0..100 {
            s.step(&p, -100.0, 0.0, 0.05);
            assert!(s.a >= -p.max_decel - 1e-9);
        }
        assert_eq!(s.v, 0.0);
        s.step(&p, 0.0, 5.0, 0.05);
        assert_eq!(s.delta, p.max_steer);
    }
}
