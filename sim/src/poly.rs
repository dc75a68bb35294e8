//! Quintic and quartic polynomials of the Frenet lattice planner (Werling et al. 2010).
//!
//! Both are stored as six coefficients `c[0] + c[1] t + ... + c[5] t^5` so callers treat them alike;
//! a quartic simply has `c[5] == 0`.

use serde::Serialize;

/// Position, velocity and acceleration of one Frenet coordinate at one instant.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Bc {
    pub p: f64,
    pub v: f64,
    pub a: f64,
}

/// A polynomial of degree <= 5 in time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Poly {
    pub c: [f64; 6],
}

impl Poly {
    /// Quintic through start state `s` and end state `e` after `t_end` seconds.
    ///
    /// Closed form of the 3x3 boundary system; `t_end` must be positive (checked by config validation).
    pub fn quintic(s: Bc, e: Bc, t_end: f64) -> Poly {
        let t = t_end;
        let (a0, a1, a2) = (s.p, s.v, s.a / 2.0);
        let h = e.p - (a0 + a1 * t + a2 * t * t);
        let dv = e.v - (a1 + 2.0 * a2 * t);
        let da = e.a - 2.0 * a2;
        let t2 = t * t;
        let t3 = t2 * t;
        let a3 = (10.0 * h - 4.0 * dv * t + 0.5 * da * t2) / t3;
        let a4 = (-15.0 * h + 7.0 * dv * t - da * t2) / (t3 * t);
        let a5 = (6.0 * h - 3.0 * dv * t + 0.5 * da * t2) / (t3 * t2);
        Poly {
            c: [a0, a1, a2, a3, a4, a5],
        }
    }

    /// Quartic from start state `s` to end velocity `v1` and acceleration `a1` after `t_end` seconds
    /// (velocity keeping: the end position is free).
    pub fn quartic(s: Bc, v1: f64, a1: f64, t_end: f64) -> Poly {
        let t = t_end;
        let (c0, c1, c2) = (s.p, s.v, s.a / 2.0);
        let dv = v1 - (c1 + 2.0 * c2 * t);
        let da = a1 - 2.0 * c2;
        let c3 = (3.0 * dv - da * t) / (3.0 * t * t);
        let c4 = (-2.0 * dv + da * t) / (4.0 * t * t * t);
        Poly {
            c: [c0, c1, c2, c3, c4, 0.0],
        }
    }

    pub fn pos(&self, t: f64) -> f64 {
        let c = &self.c;
        c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))
    }

    pub fn vel(&self, t: f64) -> f64 {
        let c = &self.c;
        c[1] + t * (2.0 * c[2] + t * (3.0 * c[3] + t * (4.0 * c[4] + t * 5.0 * c[5])))
    }

    pub fn acc(&self, t: f64) -> f64 {
        let c = &self.c;
        2.0 * c[2] + t * (6.0 * c[3] + t * (12.0 * c[4] + t * 20.0 * c[5]))
    }

    pub fn jerk(&self, t: f64) -> f64 {
        let c = &self.c;
        6.0 * c[3] + t * (24.0 * c[4] + t * 60.0 * c[5])
    }

    pub fn bc(&self, t: f64) -> Bc {
        Bc {
            p: self.pos(t),
            v: self.vel(t),
            a: self.acc(t),
        }
    }

    /// Exact integral of squared jerk over `[0, t]` (jerk is a quadratic `j0 + j1 t + j2 t^2`).
    pub fn jerk_sq_integral(&self, t: f64) -> f64 {
        let (j0, j1, j2) = (6.0 * self.c[3], 24.0 * self.c[4], 60.0 * self.c[5]);
        let t2 = t * t;
        let t3 = t2 * t;
        j0 * j0 * t
            + j0 * j1 * t2
            + (j1 * j1 + 2.0 * j0 * j2) * t3 / 3.0
            + j1 * j2 * t3 * t / 2.0
            + j2 * j2 * t3 * t2 / 5.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn quintic_reference_vectors() {
        let z = Bc::default();
        let p = Poly::quintic(z, Bc { p: 2.0, v: 0.0, a: 0.0 }, 6.0);
        assert!(close(p.c[3], 0.0925925926, 1e-9), "{:?}", p.c);
        assert!(close(p.c[4], -0.0231481481, 1e-9));
        assert!(close(p.c[5], 0.0015432099, 1e-9));

        let p = Poly::quintic(
            Bc { p: 0.5, v: 0.2, a: 0.1 },
            Bc {
                p: -2.0,
                v: 0.0,
                a: 0.0,
            },
            6.0,
        );
        let want = [0.5, 0.2, 0.05, -0.1740740741, 0.0405092593, -0.0026234568];
        for (g, w) in p.c.iter().zip(want) {
            assert!(close(*g, w, 1e-9), "{:?} vs {:?}", p.c, want);
        }
    }

    #[test]
    fn quartic_reference_vector() {
        let p = Poly::quartic(
            Bc {
                p: 0.0,
                v: 10.0 / 3.6,
                a: 0.0,
            },
            30.0 / 3.6,
            0.0,
            6.0,
        );
        assert!(close(p.c[3], 0.1543209877, 1e-9), "{:?}", p.c);
        assert!(close(p.c[4], -0.0128600823, 1e-9));
        assert_eq!(p.c[5], 0.0);
    }

    #[test]
    fn jerk_integral_matches_quadrature() {
        let p = Poly::quintic(
            Bc {
                p: 0.3,
                v: -1.0,
                a: 0.7,
            },
            Bc {
                p: 4.0,
                v: 0.5,
                a: -0.2,
            },
            4.5,
        );
        let n = 20_000;
        let h = 4.5 / n as f64;
        let num: f64 = (0..n)
            .map(|i| {
                let t = (i as f64 + 0.5) * h;
                p.jerk(t).powi(2) * h
            })
            .sum();
        assert!(close(num, p.jerk_sq_integral(4.5), 1e-6 * num.max(1.0)));
    }

    proptest! {
        #[test]
        fn quintic_meets_boundary_conditions(
            p0 in -10.0..10.0f64, v0 in -5.0..5.0f64, a0 in -3.0..3.0f64,
            p1 in -10.0..10.0f64, v1 in -5.0..5.0f64, a1 in -3.0..3.0f64,
            t in 0.5..10.0f64,
        ) {
            let s = Bc { p: p0, v: v0, a: a0 };
            let e = Bc { p: p1, v: v1, a: a1 };
            let q = Poly::quintic(s, e, t);
            let b0 = q.bc(0.0);
            let b1 = q.bc(t);
            for (g, w) in [(b0.p, p0), (b0.v, v0), (b0.a, a0), (b1.p, p1), (b1.v, v1), (b1.a, a1)] {
                prop_assert!(close(g, w, 1e-9), "got {g} want {w}");
            }
        }

        #[test]
        fn quartic_meets_boundary_conditions(
            p0 in -10.0..10.0f64, v0 in -5.0..5.0f64, a0 in -3.0..3.0f64,
            v1 in -5.0..5.0f64, a1 in -3.0..3.0f64, t in 0.5..10.0f64,
        ) {
            let q = Poly::quartic(Bc { p: p0, v: v0, a: a0 }, v1, a1, t);
            let b0 = q.bc(0.0);
            let b1 = q.bc(t);
            for (g, w) in [(b0.p, p0), (b0.v, v0), (b0.a, a0), (b1.v, v1), (b1.a, a1)] {
                prop_assert!(close(g, w, 1e-9), "got {g} want {w}");
            }
        }
    }
}
