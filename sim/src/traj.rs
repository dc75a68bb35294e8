//! A planned trajectory, the data the planner produces and the world's controllers track: sampled
//! states in world and Frenet coordinates, and interpolation along them.

use crate::path::Path;
use serde::Serialize;

/// One sampled state of a trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TrajPoint {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub s: f64,
    pub d: f64,
    pub v: f64,
    /// Longitudinal acceleration along the path (m/s^2).
    pub a: f64,
    /// Frenet derivatives kept for state continuity at the next decision.
    #[serde(skip)]
    pub s_dot: f64,
    #[serde(skip)]
    pub d_dot: f64,
    #[serde(skip)]
    pub d_ddot: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajKind {
    Lattice,
    Brake,
}

/// A trajectory in world and Frenet coordinates, sampled every `sample_dt` from t = 0.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Trajectory {
    pub kind: TrajKind,
    pub points: Vec<TrajPoint>,
    #[serde(skip)]
    pub(crate) dt: f64,
}

impl Trajectory {
    pub fn is_brake(&self) -> bool {
        self.kind == TrajKind::Brake
    }

    fn index_at(&self, t: f64) -> (usize, f64) {
        let f = (t / self.dt).max(0.0);
        let last = self.points.len() - 1;
        let i = (f as usize).min(last.saturating_sub(1));
        (i, (f - i as f64).min(1.0))
    }

    /// Planned speed and acceleration at time `t` after planning (held after the horizon).
    pub fn speed_at(&self, t: f64) -> (f64, f64) {
        let (i, w) = self.index_at(t);
        let (p, q) = (&self.points[i], &self.points[(i + 1).min(self.points.len() - 1)]);
        (p.v + w * (q.v - p.v), p.a + w * (q.a - p.a))
    }

    /// The full planned state at time `t` (for state continuity at the next decision).
    pub fn state_at(&self, t: f64) -> TrajPoint {
        let (i, w) = self.index_at(t);
        let (p, q) = (&self.points[i], &self.points[(i + 1).min(self.points.len() - 1)]);
        let l = |a: f64, b: f64| a + w * (b - a);
        TrajPoint {
            t,
            x: l(p.x, q.x),
            y: l(p.y, q.y),
            yaw: l(p.yaw, q.yaw),
            s: l(p.s, q.s),
            d: l(p.d, q.d),
            v: l(p.v, q.v),
            a: l(p.a, q.a),
            s_dot: l(p.s_dot, q.s_dot),
            d_dot: l(p.d_dot, q.d_dot),
            d_ddot: l(p.d_ddot, q.d_ddot),
        }
    }

    /// World point of the trajectory's Frenet curve at arc length `s` (the lateral offset is the
    /// trajectory's at that arc length, or its final one beyond its end).
    pub fn pursuit_point(&self, path: &Path, s: f64) -> (f64, f64) {
        let d = match self.points.iter().position(|p| p.s >= s) {
            Some(0) => self.points[0].d,
            Some(k) => {
                let (a, b) = (&self.points[k - 1], &self.points[k]);
                let w = if b.s > a.s { (s - a.s) / (b.s - a.s) } else { 1.0 };
                a.d + w * (b.d - a.d)
            }
            None => self.points.last().unwrap().d,
        };
        let (x, y, _) = path.to_world(s, d);
        (x, y)
    }
}
