//! The ego's low-level control: a PID speed controller, Pure Pursuit steering and the kinematic bicycle
//! model they drive. Pure functions of their inputs, so they can be tested on their own.

use crate::geom::wrap_angle;

/// PID on speed with acceleration feed-forward; the integral is clamped against wind-up.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SpeedPid {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub integral: f64,
    pub prev_err: f64,
}

impl SpeedPid {
    pub fn new(kp: f64, ki: f64, kd: f64) -> SpeedPid {
        SpeedPid {
            kp,
            ki,
            kd,
            ..Default::default()
        }
    }

    /// Acceleration command to move speed `v` towards `v_ref` with feed-forward `a_ff`.
    pub fn command(&mut self, v_ref: f64, a_ff: f64, v: f64, dt: f64) -> f64 {
        let err = v_ref - v;
        self.integral = (self.integral + err * dt).clamp(-2.0, 2.0);
        let derr = (err - self.prev_err) / dt;
        self.prev_err = err;
        a_ff + self.kp * err + self.ki * self.integral + self.kd * derr
    }

    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.prev_err = 0.0;
    }
}

/// Pure Pursuit steering angle for a vehicle whose footprint centre is at `(x, y)` heading `yaw`,
/// aiming its rear axle (half a wheelbase behind the centre) at `(tx, ty)`.
pub fn pure_pursuit(x: f64, y: f64, yaw: f64, wheelbase: f64, tx: f64, ty: f64) -> f64 {
    let half = wheelbase / 2.0;
    let (rx, ry) = (x - half * yaw.cos(), y - half * yaw.sin());
    let alpha = wrap_angle((ty - ry).atan2(tx - rx) - yaw);
    let dist = (tx - rx).hypot(ty - ry).max(0.5);
    (2.0 * wheelbase * alpha.sin() / dist).atan()
}

/// Kinematic bicycle state about the footprint centre.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Bicycle {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    pub steer: f64,
}

/// Limits of the bicycle model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BicycleLimits {
    pub wheelbase: f64,
    pub max_accel: f64,
    pub max_brake: f64,
    pub max_steer: f64,
    pub max_steer_rate: f64,
}

impl Bicycle {
    /// Advance by `dt` under acceleration command `a` and steering target `steer_target`, both
    /// clipped to the limits (steering also rate-limited). Returns the applied acceleration.
    pub fn step(&mut self, a: f64, steer_target: f64, lim: &BicycleLimits, dt: f64) -> f64 {
        let a = a.clamp(-lim.max_brake, lim.max_accel);
        let target = steer_target.clamp(-lim.max_steer, lim.max_steer);
        let max_d = lim.max_steer_rate * dt;
        self.steer += (target - self.steer).clamp(-max_d, max_d);
        let v1 = (self.v + a * dt).max(0.0);
        let v_mid = 0.5 * (self.v + v1);
        // Slip angle at the centre with the rear axle half a wheelbase behind it.
        let beta = (0.5 * self.steer.tan()).atan();
        self.x += v_mid * (self.yaw + beta).cos() * dt;
        self.y += v_mid * (self.yaw + beta).sin() * dt;
        self.yaw = wrap_angle(self.yaw + v_mid * beta.cos() * self.steer.tan() / lim.wheelbase * dt);
        self.v = v1;
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIM: BicycleLimits = BicycleLimits {
        wheelbase: 2.8,
        max_accel: 3.0,
        max_brake: 6.0,
        max_steer: 0.6,
        max_steer_rate: 1.2,
    };

    #[test]
    fn pure_pursuit_tracks_a_circle() {
        // Circle of radius 15 m around the origin, driven counter-clockwise at 5 m/s, starting 1 m off.
        let r = 15.0;
        let mut b = Bicycle {
            x: r + 1.0,
            y: 0.0,
            yaw: std::f64::consts::FRAC_PI_2,
            v: 5.0,
            steer: 0.0,
        };
        let mut pid = SpeedPid::new(1.5, 0.2, 0.0);
        let dt = 0.05;
        let mut worst_late = 0.0f64;
        for k in 0..1200 {
            let theta = b.y.atan2(b.x);
            let ld = 3.0f64.max(0.4 * b.v);
            let (tx, ty) = (r * (theta + ld / r).cos(), r * (theta + ld / r).sin());
            let steer = pure_pursuit(b.x, b.y, b.yaw, LIM.wheelbase, tx, ty);
            let a = pid.command(5.0, 0.0, b.v, dt);
            b.step(a, steer, &LIM, dt);
            let err = (b.x.hypot(b.y) - r).abs();
            assert!(err < 1.5, "diverged at step {k}: radial error {err}");
            if k > 200 {
                worst_late = worst_late.max(err);
            }
        }
        assert!(worst_late < 0.35, "steady-state radial error {worst_late} m");
        assert!((b.v - 5.0).abs() < 0.05, "speed {}", b.v);
    }

    #[test]
    fn limits_are_respected() {
        let mut b = Bicycle::default();
        let a = b.step(100.0, 10.0, &LIM, 0.1);
        assert_eq!(a, LIM.max_accel);
        assert!((b.steer - 0.12).abs() < 1e-12, "rate-limited steer {}", b.steer);
        let mut b = Bicycle {
            v: 0.2,
            ..Default::default()
        };
        b.step(-100.0, 0.0, &LIM, 0.1);
        assert_eq!(b.v, 0.0, "never reverses");
    }
}
