//! Oriented boxes and the separating-axis overlap test used for ground-truth collisions and planning.

/// A vehicle footprint: centre, heading and half extents (half length along the heading, half width across).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub half_len: f64,
    pub half_wid: f64,
}

impl Obb {
    pub fn new(x: f64, y: f64, yaw: f64, length: f64, width: f64) -> Obb {
        Obb {
            x,
            y,
            yaw,
            half_len: length / 2.0,
            half_wid: width / 2.0,
        }
    }

    /// Radius of the circle around the box: a cheap pre-filter before the exact test.
    pub fn radius(&self) -> f64 {
        self.half_len.hypot(self.half_wid)
    }

    /// The same box grown by `m` on every side (planning safety margin).
    pub fn inflated(&self, m: f64) -> Obb {
        Obb {
            half_len: self.half_len + m,
            half_wid: self.half_wid + m,
            ..*self
        }
    }

    pub fn corners(&self) -> [(f64, f64); 4] {
        let (s, c) = self.yaw.sin_cos();
        let (lx, ly) = (c * self.half_len, s * self.half_len);
        let (wx, wy) = (-s * self.half_wid, c * self.half_wid);
        [
            (self.x + lx + wx, self.y + ly + wy),
            (self.x + lx - wx, self.y + ly - wy),
            (self.x - lx - wx, self.y - ly - wy),
            (self.x - lx + wx, self.y - ly + wy),
        ]
    }

    /// Separating-axis test on the four face normals. Touching boxes (zero gap) count as overlapping,
    /// so a collision is never missed through rounding at contact.
    pub fn overlaps(&self, o: &Obb) -> bool {
        let (dx, dy) = (o.x - self.x, o.y - self.y);
        let r = self.radius() + o.radius();
        if dx * dx + dy * dy > r * r {
            return false;
        }
        let (s1, c1) = self.yaw.sin_cos();
        let (s2, c2) = o.yaw.sin_cos();
        let axes = [(c1, s1), (-s1, c1), (c2, s2), (-s2, c2)];
        for (ax, ay) in axes {
            let dist = (dx * ax + dy * ay).abs();
            let p1 = self.half_len * (c1 * ax + s1 * ay).abs() + self.half_wid * (-s1 * ax + c1 * ay).abs();
            let p2 = o.half_len * (c2 * ax + s2 * ay).abs() + o.half_wid * (-s2 * ax + c2 * ay).abs();
            if dist > p1 + p2 + 1e-12 {
                return false;
            }
        }
        true
    }
}

/// Wrap an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::FRAC_PI_4;

    #[test]
    fn separated_touching_contained() {
        let a = Obb::new(0.0, 0.0, 0.0, 4.0, 2.0);
        assert!(!a.overlaps(&Obb::new(4.1, 0.0, 0.0, 4.0, 2.0)), "separated along x");
        assert!(a.overlaps(&Obb::new(4.0, 0.0, 0.0, 4.0, 2.0)), "touching faces");
        assert!(a.overlaps(&Obb::new(0.2, 0.1, 0.3, 1.0, 0.5)), "contained");
        assert!(Obb::new(0.2, 0.1, 0.3, 1.0, 0.5).overlaps(&a), "contained, other order");
    }

    #[test]
    fn rotated_boxes() {
        let a = Obb::new(0.0, 0.0, 0.0, 4.0, 2.0);
        // A diamond whose corner points at a's right face: its corner reaches x = 2 + 0.5 - sqrt(2)*... exact check.
        let d = Obb::new(3.0, 0.0, FRAC_PI_4, 2.0, 2.0);
        // Corner of d nearest to a is at x = 3 - sqrt(2) = 1.586 < 2: overlap.
        assert!(a.overlaps(&d));
        let d = Obb::new(3.5, 0.0, FRAC_PI_4, 2.0, 2.0);
        // Nearest corner at 3.5 - 1.414 = 2.086 > 2: separated, though the circles overlap.
        assert!(!a.overlaps(&d));
        // Separated only along an axis of the rotated box (not of a): corner-to-corner near miss.
        let e = Obb::new(3.1, 2.1, FRAC_PI_4, 2.0, 2.0);
        let corner_dist = {
            // distance from d's centre to a's corner (2,1) projected on e's diagonal axis
            let (ax, ay) = (FRAC_PI_4.cos(), FRAC_PI_4.sin());
            ((3.1 - 2.0) * ax + (2.1 - 1.0) * ay).abs()
        };
        assert!(corner_dist > 1.0, "set-up: the near miss is real");
        assert!(!a.overlaps(&e));
    }

    fn point_in(b: &Obb, px: f64, py: f64) -> bool {
        let (s, c) = b.yaw.sin_cos();
        let (dx, dy) = (px - b.x, py - b.y);
        (dx * c + dy * s).abs() <= b.half_len && (-dx * s + dy * c).abs() <= b.half_wid
    }

    proptest! {
        // Any corner of one box inside the other implies overlap (SAT must agree).
        #[test]
        fn corner_inside_implies_overlap(
            x in -5.0..5.0f64, y in -5.0..5.0f64, yaw in -3.2..3.2f64,
            l in 0.5..5.0f64, w in 0.5..3.0f64,
        ) {
            let a = Obb::new(0.0, 0.0, 0.4, 4.5, 1.9);
            let b = Obb::new(x, y, yaw, l, w);
            let inside = b.corners().iter().any(|&(px, py)| point_in(&a, px, py))
                || a.corners().iter().any(|&(px, py)| point_in(&b, px, py));
            if inside {
                prop_assert!(a.overlaps(&b));
            }
            prop_assert_eq!(a.overlaps(&b), b.overlaps(&a));
        }
    }

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
