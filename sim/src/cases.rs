//! The case library: a fixed, enumerated list of deterministic traffic cases (the experiment the
//! paper's authors ran), the built-in `paper` library, jittered copies and the evaluation order.
//!
//! **Coordinates.** A vehicle's `offset` is measured along its lane from the ego's stem centre line
//! (our `x = w/2`, the authors' CARLA `x = 137`, where the ego's path crosses the main road),
//! positive upstream: an eastbound (`left`) vehicle at CARLA `x` has offset `137 − x`, a westbound
//! (`right`) one `x − 137`. A negative offset means the vehicle starts past the ego's path (a leader
//! in the exit lane, or one driving away). Positions are vehicle centres; every vehicle starts at
//! `speed` (the authors': at rest) and drives its fixed IDM driver.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CaseError {
    #[error("case library is empty")]
    Empty,
    #[error("case {case}: {why}")]
    Case { case: usize, why: String },
    #[error("case library driver: {0}")]
    Driver(String),
}

/// Which approach a case vehicle arrives on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// Eastbound, in the near lane, arriving from the ego's left.
    Left,
    /// Westbound, in the far lane (the ego's exit lane), arriving from the ego's right.
    Right,
}

/// One vehicle of a case.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaseVehicle {
    pub side: Side,
    /// Metres upstream of the ego's path along the vehicle's lane (negative: already past it).
    pub offset: f64,
    /// Initial speed (m/s).
    #[serde(default)]
    pub speed: f64,
    /// Turns into the stem instead of going straight.
    #[serde(default)]
    pub turn: bool,
    /// This vehicle's IDM desired speed (m/s), if not the library's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub desired_speed: Option<f64>,
}

/// One traffic case.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Case {
    #[serde(rename = "vehicle")]
    pub vehicles: Vec<CaseVehicle>,
}

/// The fixed IDM driver every case vehicle uses (no randomness, nobody ignores the ego).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CaseDriver {
    /// IDM desired speed (m/s); Town02's 30 km/h limit is the anchor.
    pub desired_speed: f64,
    /// IDM safe time headway (s).
    pub time_headway: f64,
    /// IDM standstill gap (m).
    pub min_gap: f64,
    /// IDM maximum acceleration (m/s²).
    pub accel: f64,
    /// IDM comfortable deceleration (m/s²).
    pub comfort_brake: f64,
    pub vehicle_length: f64,
    /// How far ahead it reacts to what is in its path (the ego included): `lookahead_time` s of
    /// travel, at least `min_lookahead` m. CARLA's Traffic Manager looks a short, speed-dependent
    /// distance ahead, so it reacts late to a car crossing in front of it.
    pub lookahead_time: f64,
    pub min_lookahead: f64,
}

impl Default for CaseDriver {
    /// Calibrated once against the lattice baseline alone (`docs/scenario.md`, "Case library").
    fn default() -> Self {
        CaseDriver {
            desired_speed: 30.0 / 3.6,
            time_headway: 1.0,
            min_gap: 2.0,
            accel: 4.0,
            comfort_brake: 2.5,
            vehicle_length: 4.5,
            lookahead_time: 4.0,
            min_lookahead: 25.0,
        }
    }
}

/// A case library as a file holds it: `[driver]` and `[[case]]` entries with `[[case.vehicle]]`s.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaseLibrary {
    #[serde(default)]
    pub name: String,
    #[serde(default)]
    pub driver: CaseDriver,
    #[serde(rename = "case", default)]
    pub cases: Vec<Case>,
}

/// Group sizes of the paper library, in library order.
pub const PAPER_GROUPS: [(&str, usize); 5] = [
    ("1 from the left", 10),
    ("1 from the right", 10),
    ("1 + 1", 100),
    ("2 right + 1 left", 600),
    ("3 right + 2 left", 600),
];

fn car(side: Side, carla_x: f64) -> CaseVehicle {
    let offset = match side {
        Side::Left => 137.0 - carla_x,
        Side::Right => carla_x - 137.0,
    };
    CaseVehicle {
        side,
        offset,
        speed: 0.0,
        turn: false,
        desired_speed: None,
    }
}

impl CaseLibrary {
    /// The authors' 1,320 cases (`CarEnv_02_Intersection_fixed`), translated to offsets.
    pub fn paper() -> CaseLibrary {
        let mut cases = Vec::with_capacity(1320);
        let one = |v: Vec<CaseVehicle>| Case { vehicles: v };
        for i in 0..10 {
            cases.push(one(vec![car(Side::Left, 92.0 + 5.0 * i as f64)]));
        }
        for i in 0..10 {
            cases.push(one(vec![car(Side::Right, 127.0 + 3.0 * i as f64)]));
        }
        for i in 0..10 {
            for j in 0..10 {
                let (r, l) = (125.0 + 3.0 * i as f64, 92.0 + 5.0 * j as f64);
                cases.push(one(vec![car(Side::Right, r), car(Side::Left, l)]));
            }
        }
        // The two larger groups share one grid: right at 125 + 3i, left at 92 + 5j, spacing k.
        let ks = [8.0, 10.0, 12.0, 14.0, 16.0, 18.0];
        let grid = |cases: &mut Vec<Case>, make: &dyn Fn(f64, f64, f64) -> Vec<CaseVehicle>| {
            for i in 0..10 {
                for j in 0..10 {
                    for k in ks {
                        cases.push(one(make(125.0 + 3.0 * i as f64, 92.0 + 5.0 * j as f64, k)));
                    }
                }
            }
        };
        grid(&mut cases, &|r, l, k| {
            vec![car(Side::Right, r), car(Side::Right, r + k), car(Side::Left, l)]
        });
        grid(&mut cases, &|r, l, k| {
            vec![
                car(Side::Right, r),
                car(Side::Right, r + k),
                car(Side::Right, r + k + 40.0),
                car(Side::Left, l),
                car(Side::Left, l + k + 20.0),
            ]
        });
        CaseLibrary {
            name: "paper".into(),
            driver: CaseDriver::default(),
            cases,
        }
    }

    pub fn from_toml(text: &str) -> Result<CaseLibrary, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a case library serialises")
    }

    /// Refuse what cannot be simulated: no cases, a vehicle off its lane's `reach` (m from the ego's
    /// path either way), non-finite numbers, speeds outside [0, 20] m/s, two vehicles overlapping.
    pub fn validate(&self, reach: f64) -> Result<(), CaseError> {
        let d = &self.driver;
        for (n, v, lo, hi) in [
            ("desired_speed", d.desired_speed, 0.5, 40.0),
            ("time_headway", d.time_headway, 0.1, 10.0),
            ("min_gap", d.min_gap, 0.0, 20.0),
            ("accel", d.accel, 0.1, 10.0),
            ("comfort_brake", d.comfort_brake, 0.1, 10.0),
            ("vehicle_length", d.vehicle_length, 2.0, 20.0),
            ("lookahead_time", d.lookahead_time, 0.1, 10.0),
            ("min_lookahead", d.min_lookahead, 1.0, 100.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(CaseError::Driver(format!("{n} must lie in [{lo}, {hi}], got {v}")));
            }
        }
        if self.cases.is_empty() {
            return Err(CaseError::Empty);
        }
        for (c, case) in self.cases.iter().enumerate() {
            let bad = |why: String| Err(CaseError::Case { case: c, why });
            if case.vehicles.is_empty() {
                return bad("has no vehicles".into());
            }
            for (k, v) in case.vehicles.iter().enumerate() {
                if !(v.offset.is_finite() && v.offset.abs() <= reach) {
                    return bad(format!(
                        "vehicle {k} is off the road: offset {} outside ±{reach} m",
                        v.offset
                    ));
                }
                if !(v.speed.is_finite() && (0.0..=20.0).contains(&v.speed)) {
                    return bad(format!("vehicle {k}: speed must lie in [0, 20] m/s, got {}", v.speed));
                }
                if let Some(s) = v.desired_speed {
                    if !(s.is_finite() && (0.5..=40.0).contains(&s)) {
                        return bad(format!("vehicle {k}: desired_speed must lie in [0.5, 40] m/s, got {s}"));
                    }
                }
                for (j, u) in case.vehicles.iter().enumerate().take(k) {
                    if u.side == v.side && (u.offset - v.offset).abs() < d.vehicle_length {
                        return bad(format!("vehicles {j} and {k} overlap in the same lane"));
                    }
                }
            }
        }
        Ok(())
    }

    /// Group of a case: its vehicle count (1, 2, 3, 5 in the paper library).
    pub fn group(&self, case: usize) -> usize {
        self.cases[case].vehicles.len()
    }

    /// The evaluation order: round robin over the groups (by vehicle count, smallest first), and
    /// within a group a golden-ratio stride, so the first N cases cover every group and spread over
    /// each group's positions. A permutation of `0..len`.
    pub fn order(&self) -> Vec<u32> {
        let mut groups: Vec<(usize, Vec<u32>)> = Vec::new();
        for (i, c) in self.cases.iter().enumerate() {
            let g = c.vehicles.len();
            match groups.iter_mut().find(|(n, _)| *n == g) {
                Some((_, v)) => v.push(i as u32),
                None => groups.push((g, vec![i as u32])),
            }
        }
        groups.sort_by_key(|(n, _)| *n);
        let spread: Vec<Vec<u32>> = groups
            .into_iter()
            .map(|(_, m)| {
                let stride = coprime_stride(m.len());
                (0..m.len()).map(|k| m[(k * stride) % m.len()]).collect()
            })
            .collect();
        let longest = spread.iter().map(Vec::len).max().unwrap_or(0);
        (0..longest)
            .flat_map(|k| spread.iter().filter_map(move |g| g.get(k).copied()))
            .collect()
    }

    /// The same library with every vehicle's offset moved by a uniform ±`dx` m and its speed by
    /// ±`dv` m/s (clamped at 0), drawn from `seed` and the case index: a pure function of `seed`.
    /// A draw that would make two vehicles overlap is redrawn (at most 100 times, then left as is).
    pub fn jittered(&self, seed: u64, dx: f64, dv: f64) -> CaseLibrary {
        let mut out = self.clone();
        let len = self.driver.vehicle_length;
        for (c, case) in out.cases.iter_mut().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(crate::episode_seed(seed, c as u64));
            let orig = case.vehicles.clone();
            for _ in 0..100 {
                for (v, o) in case.vehicles.iter_mut().zip(&orig) {
                    v.offset = o.offset + rng.gen_range(-dx..=dx);
                    v.speed = (o.speed + rng.gen_range(-dv..=dv)).max(0.0);
                }
                let vs = &case.vehicles;
                let clear = vs.iter().enumerate().all(|(k, v)| {
                    vs[..k]
                        .iter()
                        .all(|u| u.side != v.side || (u.offset - v.offset).abs() >= len)
                });
                if clear {
                    break;
                }
                case.vehicles.clone_from(&orig);
            }
        }
        out.name = format!("{} jittered {seed}", self.name);
        out
    }
}

/// The stride nearest `len / φ` that is coprime with `len`.
fn coprime_stride(len: usize) -> usize {
    if len <= 2 {
        return 1;
    }
    let want = (len as f64 / 1.618_033_988_75).round() as usize;
    (0..len)
        .flat_map(|d| [want + d, want.saturating_sub(d)])
        .find(|&s| s > 0 && s < len && gcd(s, len) == 1)
        .unwrap_or(1)
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_library_has_the_authors_groups() {
        let lib = CaseLibrary::paper();
        assert_eq!(lib.cases.len(), 1320);
        lib.validate(90.0).unwrap();
        let mut start = 0;
        for (name, n) in PAPER_GROUPS {
            let g = &lib.cases[start..start + n];
            let counts: Vec<usize> = g.iter().map(|c| c.vehicles.len()).collect();
            let want = match name {
                "1 from the left" | "1 from the right" => 1,
                "1 + 1" => 2,
                "2 right + 1 left" => 3,
                _ => 5,
            };
            assert!(counts.iter().all(|&c| c == want), "{name}");
            start += n;
        }
        // The first left case is 45 m upstream; the first right case 10 m past the ego's path.
        assert_eq!(lib.cases[0].vehicles[0].offset, 45.0);
        assert_eq!(lib.cases[10].vehicles[0].offset, -10.0);
    }

    #[test]
    fn a_library_file_round_trips() {
        let lib = CaseLibrary::paper();
        let back = CaseLibrary::from_toml(&lib.to_toml()).unwrap();
        assert_eq!(back, lib);
    }

    #[test]
    fn malformed_libraries_are_refused_naming_the_entry() {
        let e = CaseLibrary::from_toml("[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 3.0\nwobble = 1\n")
            .unwrap_err();
        assert!(e.contains("wobble"), "{e}");
        let one = |body: &str| {
            let text = format!(
                "[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 3.0\n[[case]]\n[[case.vehicle]]\n{body}\n"
            );
            CaseLibrary::from_toml(&text)
                .unwrap()
                .validate(90.0)
                .unwrap_err()
                .to_string()
        };
        let e = one("side = \"right\"\noffset = 300.0");
        assert!(e.starts_with("case 1: vehicle 0 is off the road"), "{e}");
        let e = one("side = \"right\"\noffset = nan");
        assert!(e.starts_with("case 1:") && e.contains("off the road"), "{e}");
        let e = one("side = \"right\"\noffset = 3.0\nspeed = -1.0");
        assert!(e.contains("speed must lie"), "{e}");
        let text = "[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 3.0\n[[case.vehicle]]\nside = \"left\"\noffset = 5.0\n";
        let e = CaseLibrary::from_toml(text)
            .unwrap()
            .validate(90.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("case 0: vehicles 0 and 1 overlap"), "{e}");
        assert_eq!(
            CaseLibrary::from_toml("").unwrap().validate(90.0),
            Err(CaseError::Empty)
        );
    }

    #[test]
    fn the_order_is_a_permutation_that_covers_every_group_early() {
        let lib = CaseLibrary::paper();
        let order = lib.order();
        let mut seen = order.clone();
        seen.sort();
        assert_eq!(seen, (0..1320).collect::<Vec<u32>>());
        let first: std::collections::BTreeSet<usize> = order[..4].iter().map(|&c| lib.group(c as usize)).collect();
        assert_eq!(first.into_iter().collect::<Vec<_>>(), vec![1, 2, 3, 5]);
        // Within a group, the first few picks spread over the positions (not one row of the grid).
        let two: Vec<u32> = order
            .iter()
            .copied()
            .filter(|&c| lib.group(c as usize) == 2)
            .take(10)
            .collect();
        let rights: std::collections::BTreeSet<i64> = two
            .iter()
            .map(|&c| lib.cases[c as usize].vehicles[0].offset as i64)
            .collect();
        assert!(rights.len() >= 5, "{rights:?}");
    }

    #[test]
    fn jitter_is_a_pure_function_of_its_seed_and_bounded() {
        let lib = CaseLibrary::paper();
        let a = lib.jittered(3, 2.0, 1.0);
        assert_eq!(a, lib.jittered(3, 2.0, 1.0));
        assert_ne!(a, lib.jittered(4, 2.0, 1.0));
        a.validate(95.0).unwrap();
        for (x, y) in a.cases.iter().zip(&lib.cases) {
            for (u, v) in x.vehicles.iter().zip(&y.vehicles) {
                assert!((u.offset - v.offset).abs() <= 2.0 && (u.speed - v.speed).abs() <= 1.0);
            }
        }
    }
}
