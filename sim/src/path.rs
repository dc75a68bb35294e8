//! Reference paths: a natural cubic spline through waypoints, resampled by arc length, with Frenet
//! conversions. Used for the ego's left-turn reference line and for every traffic route.

use crate::geom::wrap_angle;

/// A pose on a path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub kappa: f64,
}

/// A path sampled every `ds` metres of arc length. Beyond either end it continues as a straight line
/// along the end heading, so trajectories that overrun the table stay well defined.
#[derive(Clone, Debug)]
pub struct Path {
    ds: f64,
    x: Vec<f64>,
    y: Vec<f64>,
    yaw: Vec<f64>,
    kappa: Vec<f64>,
}

/// One-dimensional natural cubic spline over strictly increasing knots.
struct Spline1 {
    t: Vec<f64>,
    a: Vec<f64>,
    m: Vec<f64>, // second derivatives at the knots
}

impl Spline1 {
    fn new(t: &[f64], a: &[f64]) -> Spline1 {
        let n = t.len();
        let mut m = vec![0.0; n];
        if n > 2 {
            // Thomas algorithm on the tridiagonal system for interior second derivatives.
            let mut c_prime = vec![0.0; n];
            let mut d_prime = vec![0.0; n];
            for i in 1..n - 1 {
                let h0 = t[i] - t[i - 1];
                let h1 = t[i + 1] - t[i];
                let lower = h0;
                let diag = 2.0 * (h0 + h1);
                let upper = h1;
                let rhs = 6.0 * ((a[i + 1] - a[i]) / h1 - (a[i] - a[i - 1]) / h0);
                let denom = diag - lower * c_prime[i - 1];
                c_prime[i] = upper / denom;
                d_prime[i] = (rhs - lower * d_prime[i - 1]) / denom;
            }
            for i in (1..n - 1).rev() {
                m[i] = d_prime[i] - c_prime[i] * m[i + 1];
            }
        }
        Spline1 {
            t: t.to_vec(),
            a: a.to_vec(),
            m,
        }
    }

    /// Value, first and second derivative at `u`.
    fn eval(&self, u: f64) -> (f64, f64, f64) {
        let n = self.t.len();
        let i = match self.t.partition_point(|&k| k <= u) {
            0 => 0,
            k if k >= n => n - 2,
            k => k - 1,
        };
        let h = self.t[i + 1] - self.t[i];
        let (m0, m1) = (self.m[i], self.m[i + 1]);
        let (y0, y1) = (self.a[i], self.a[i + 1]);
        let a = (self.t[i + 1] - u) / h;
        let b = (u - self.t[i]) / h;
        let v = a * y0 + b * y1 + ((a * a * a - a) * m0 + (b * b * b - b) * m1) * h * h / 6.0;
        let d1 = (y1 - y0) / h + (-(3.0 * a * a - 1.0) * m0 + (3.0 * b * b - 1.0) * m1) * h / 6.0;
        let d2 = a * m0 + b * m1;
        (v, d1, d2)
    }
}

impl Path {
    /// Fit a natural cubic spline through `pts` (parameterised by chord length) and resample it
    /// every `ds` metres of arc length.
    pub fn spline_through(pts: &[(f64, f64)], ds: f64) -> Path {
        assert!(
            pts.len() >= 2 && ds > 0.0,
            "a path needs two points and a positive step"
        );
        let mut knots = vec![0.0];
        for w in pts.windows(2) {
            let d = (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1);
            knots.push(knots.last().unwrap() + d.max(1e-9));
        }
        let xs: Vec<f64> = pts.iter().map(|p| p.0).collect();
        let ys: Vec<f64> = pts.iter().map(|p| p.1).collect();
        let sx = Spline1::new(&knots, &xs);
        let sy = Spline1::new(&knots, &ys);
        // Integrate arc length on a fine parameter grid, then pick samples every `ds`.
        let total_u = *knots.last().unwrap();
        let fine = ds / 8.0;
        let steps = (total_u / fine).ceil() as usize;
        let (mut x, mut y, mut yaw, mut kappa) = (vec![], vec![], vec![], vec![]);
        let mut arc = 0.0;
        let mut next = 0.0;
        let mut prev = (sx.eval(0.0).0, sy.eval(0.0).0);
        for k in 0..=steps {
            let u = (k as f64 * fine).min(total_u);
            let (px, dx, ddx) = sx.eval(u);
            let (py, dy, ddy) = sy.eval(u);
            arc += (px - prev.0).hypot(py - prev.1);
            prev = (px, py);
            while arc >= next - 1e-12 {
                x.push(px);
                y.push(py);
                yaw.push(dy.atan2(dx));
                let sp = (dx * dx + dy * dy).sqrt().max(1e-9);
                kappa.push((dx * ddy - dy * ddx) / (sp * sp * sp));
                next += ds;
            }
        }
        Path { ds, x, y, yaw, kappa }
    }

    pub fn length(&self) -> f64 {
        (self.x.len() - 1) as f64 * self.ds
    }

    pub fn ds(&self) -> f64 {
        self.ds
    }

    /// Pose at arc length `s`, linearly interpolated; straight extrapolation outside `[0, length]`.
    pub fn pose(&self, s: f64) -> PathPose {
        let last = self.x.len() - 1;
        if s <= 0.0 || s >= self.length() {
            let i = if s <= 0.0 { 0 } else { last };
            let off = if s <= 0.0 { s } else { s - self.length() };
            let (sn, cs) = self.yaw[i].sin_cos();
            return PathPose {
                x: self.x[i] + off * cs,
                y: self.y[i] + off * sn,
                yaw: self.yaw[i],
                kappa: 0.0,
            };
        }
        let f = s / self.ds;
        let i = (f as usize).min(last - 1);
        let w = f - i as f64;
        PathPose {
            x: self.x[i] + w * (self.x[i + 1] - self.x[i]),
            y: self.y[i] + w * (self.y[i + 1] - self.y[i]),
            yaw: self.yaw[i] + w * wrap_angle(self.yaw[i + 1] - self.yaw[i]),
            kappa: self.kappa[i] + w * (self.kappa[i + 1] - self.kappa[i]),
        }
    }

    /// World position of Frenet point `(s, d)`, `d` positive to the left of the path.
    pub fn to_world(&self, s: f64, d: f64) -> (f64, f64, PathPose) {
        let p = self.pose(s);
        let (sn, cs) = p.yaw.sin_cos();
        (p.x - d * sn, p.y + d * cs, p)
    }

    /// Project a world point onto the path, searching arc lengths in `[s_lo, s_hi]`.
    /// Returns `(s, d)`; a coarse 1 m scan is refined on the sample grid and then on the segment.
    pub fn project(&self, px: f64, py: f64, s_lo: f64, s_hi: f64) -> (f64, f64) {
        let last = self.x.len() - 1;
        let lo = ((s_lo.max(0.0) / self.ds) as usize).min(last);
        let hi = ((s_hi.min(self.length()) / self.ds).ceil() as usize).clamp(lo, last);
        let d2 = |i: usize| (self.x[i] - px).powi(2) + (self.y[i] - py).powi(2);
        let stride = ((1.0 / self.ds) as usize).max(1);
        let mut best = lo;
        let mut best_d = d2(lo);
        let mut i = lo;
        while i <= hi {
            let d = d2(i);
            if d < best_d {
                best_d = d;
                best = i;
            }
            i += stride;
        }
        if d2(hi) < best_d {
            best = hi;
        }
        let a = best.saturating_sub(stride).max(lo);
        let b = (best + stride).min(hi);
        let mut best_d = d2(best);
        for j in a..=b {
            let d = d2(j);
            if d < best_d {
                best_d = d;
                best = j;
            }
        }
        // Refine on the segment towards the better neighbour.
        let (i0, i1) = if best == last || (best > 0 && d2(best - 1) < d2((best + 1).min(last))) {
            (best.saturating_sub(1), best)
        } else {
            (best, (best + 1).min(last))
        };
        let (sx, sy) = (self.x[i1] - self.x[i0], self.y[i1] - self.y[i0]);
        let len2 = sx * sx + sy * sy;
        let mut w = if len2 > 0.0 {
            ((px - self.x[i0]) * sx + (py - self.y[i0]) * sy) / len2
        } else {
            0.0
        };
        // Allow extrapolation only past the table's own ends.
        if !(i0 == 0 && w < 0.0 || i1 == last && w > 1.0) {
            w = w.clamp(0.0, 1.0);
        }
        let s = (i0 as f64 + w) * self.ds;
        let p = self.pose(s);
        let (sn, cs) = p.yaw.sin_cos();
        let d = -(px - p.x) * sn + (py - p.y) * cs;
        (s, d)
    }
}

/// Waypoints of a straight segment from `a` to `b`, about every `step` metres, excluding `b`.
pub fn line_pts(a: (f64, f64), b: (f64, f64), step: f64) -> Vec<(f64, f64)> {
    let len = (b.0 - a.0).hypot(b.1 - a.1);
    let n = (len / step).ceil().max(1.0) as usize;
    (0..n)
        .map(|i| {
            let w = i as f64 / n as f64;
            (a.0 + w * (b.0 - a.0), a.1 + w * (b.1 - a.1))
        })
        .collect()
}

/// Waypoints of a circular arc around `c` of radius `r` from angle `a0` to `a1`, excluding the end.
pub fn arc_pts(c: (f64, f64), r: f64, a0: f64, a1: f64, step: f64) -> Vec<(f64, f64)> {
    let n = ((a1 - a0).abs() * r / step).ceil().max(1.0) as usize;
    (0..n)
        .map(|i| {
            let a = a0 + (a1 - a0) * i as f64 / n as f64;
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_line_is_exact() {
        let p = Path::spline_through(&[(0.0, 0.0), (5.0, 0.0), (10.0, 0.0)], 0.1);
        assert!((p.length() - 10.0).abs() < 0.11);
        let q = p.pose(3.33);
        assert!((q.x - 3.33).abs() < 1e-6 && q.y.abs() < 1e-9 && q.kappa.abs() < 1e-9);
        let (s, d) = p.project(4.2, 1.5, 0.0, 10.0);
        assert!((s - 4.2).abs() < 1e-6 && (d - 1.5).abs() < 1e-9, "{s} {d}");
        let (x, y, _) = p.to_world(12.0, -1.0);
        assert!((x - 12.0).abs() < 0.11 && (y + 1.0).abs() < 1e-9);
    }

    #[test]
    fn circle_curvature_and_projection() {
        let r = 10.0;
        let mut pts = arc_pts((0.0, 0.0), r, 0.0, std::f64::consts::PI, 1.0);
        pts.push((-r, 0.0));
        let p = Path::spline_through(&pts, 0.1);
        assert!((p.length() - std::f64::consts::PI * r).abs() < 0.1);
        let mid = p.pose(p.length() / 2.0);
        assert!((mid.kappa - 1.0 / r).abs() < 0.01, "kappa {}", mid.kappa);
        // A point 1 m outside the circle at 90 degrees projects to d = -1 (right of a CCW path).
        let (s, d) = p.project(0.0, r + 1.0, 0.0, p.length());
        assert!((s - p.length() / 2.0).abs() < 0.05, "s {s}");
        assert!((d + 1.0).abs() < 0.01, "d {d}");
    }
}
