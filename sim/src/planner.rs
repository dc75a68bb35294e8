//! The Frenet lattice planner (paper section IV.B, Werling et al. 2010): candidate trajectories, their
//! cost, the brake trajectory, and collision checking against constant-velocity predictions.
//!
//! **Invariant**: action index `i` always means the same end state. For `i < n * L` (n end speeds,
//! L lateral offsets) candidate `i` ends at lateral offset `lateral_offsets[i / n]` and end speed
//! `min_speed + (max_speed - min_speed) * (i % n) / (n - 1)`; the last index is the brake trajectory.
//! With the defaults (n = 7, offsets [0]) actions 0..=6 end at 0, 5, 10, 15, 20, 25, 30 km/h and
//! action 7 brakes.

use crate::config::{Config, PlannerConfig};
use crate::geom::Obb;
use crate::path::Path;
use crate::poly::{Bc, Poly};
use crate::traj::{TrajKind, TrajPoint, Trajectory};
use crate::world::Npc;
use serde::Serialize;

/// The Frenet state a plan starts from: longitudinal (s) and lateral (d) boundary conditions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct FrenetState {
    pub lon: Bc,
    pub lat: Bc,
}

/// One action of the lattice: its polynomials, cost and collision verdict.
#[derive(Clone, Debug, Serialize)]
pub struct Candidate {
    pub index: usize,
    pub kind: TrajKind,
    /// Target lateral offset (m) and end speed (m/s).
    pub d_end: f64,
    pub v_end: f64,
    /// Lateral boundary conditions [start, end] and the quintic's coefficients.
    pub lat_bc: [Bc; 2],
    pub lat_coeffs: [f64; 6],
    /// Longitudinal boundary conditions [start, end] and the quartic's coefficients (for the brake
    /// trajectory: the constant-deceleration profile until standstill).
    pub lon_bc: [Bc; 2],
    pub lon_coeffs: [f64; 6],
    #[serde(rename = "T")]
    pub t_end: f64,
    pub jerk: f64,
    pub cost: f64,
    /// The baseline's verdict against constant-velocity predictions.
    pub collides: bool,
    /// Time of the first predicted collision, if any.
    pub collision_t: Option<f64>,
    /// Sampled states `t, x, y, yaw, s, d, v, a` every `sample_dt` from t = 0.
    #[serde(rename = "samples", serialize_with = "points_only")]
    pub traj: Trajectory,
}

fn points_only<S: serde::Serializer>(t: &Trajectory, s: S) -> Result<S::Ok, S::Error> {
    t.points.serialize(s)
}

/// Everything planned at one decision.
#[derive(Clone, Debug, Serialize)]
pub struct PlanSet {
    pub start: FrenetState,
    /// All actions, index = action id; the last one is the brake trajectory.
    pub candidates: Vec<Candidate>,
    /// Candidate indices (brake excluded) sorted by increasing cost.
    pub by_cost: Vec<usize>,
    /// The baseline policy's action: the cheapest candidate that passes collision checking, else brake.
    pub baseline_action: usize,
}

impl PlanSet {
    pub fn brake_action(&self) -> usize {
        self.candidates.len() - 1
    }
}

/// An obstacle prediction sample: an inflated box at one time step.
#[derive(Clone, Copy)]
struct Pred {
    obb: Obb,
    r: f64,
}

/// Plans lattices; keeps scratch buffers so planning allocates little.
#[derive(Clone, Debug)]
pub struct Planner {
    cfg: PlannerConfig,
    ego_len: f64,
    ego_wid: f64,
    brake_decel: f64,
    samples: usize,
}

impl Planner {
    pub fn new(cfg: &Config) -> Planner {
        let p = &cfg.planner;
        Planner {
            cfg: p.clone(),
            ego_len: cfg.ego.length,
            ego_wid: cfg.ego.width,
            brake_decel: cfg.ego.max_brake,
            samples: (p.t_end / p.sample_dt).round() as usize,
        }
    }

    /// End state (lateral offset, end speed in m/s) of lattice action `i`.
    pub fn end_state(&self, i: usize) -> (f64, f64) {
        let n = self.cfg.n;
        let d = self.cfg.lateral_offsets[i / n];
        let frac = if n > 1 { (i % n) as f64 / (n - 1) as f64 } else { 1.0 };
        let v = (self.cfg.min_speed_kmh + (self.cfg.max_speed_kmh - self.cfg.min_speed_kmh) * frac) / 3.6;
        (d, v)
    }

    pub fn n_lattice(&self) -> usize {
        self.cfg.n * self.cfg.lateral_offsets.len()
    }

    /// Generate every candidate and the brake trajectory from `start`, cost them, and check them against
    /// constant-velocity predictions of `npcs`.
    pub fn plan(&self, path: &Path, start: FrenetState, npcs: &[Npc], ego_yaw: f64) -> PlanSet {
        let t_end = self.cfg.t_end;
        let v_target = self.cfg.max_speed_kmh / 3.6;
        let mut candidates = Vec::with_capacity(self.n_lattice() + 1);
        for i in 0..self.n_lattice() {
            let (d_end, v_end) = self.end_state(i);
            let lat_end = Bc {
                p: d_end,
                v: 0.0,
                a: 0.0,
            };
            let lat = Poly::quintic(start.lat, lat_end, t_end);
            let lon = Poly::quartic(start.lon, v_end, 0.0, t_end);
            let jerk = lat.jerk_sq_integral(t_end) + lon.jerk_sq_integral(t_end);
            let h = (v_target - v_end).powi(2) + d_end * d_end;
            let cost = self.cfg.k_j * jerk + self.cfg.k_t * t_end + self.cfg.k_p * h;
            let traj = self.sample(path, &lat, |t| (lon.pos(t), lon.vel(t), lon.acc(t)), TrajKind::Lattice);
            candidates.push(Candidate {
                index: i,
                kind: TrajKind::Lattice,
                d_end,
                v_end,
                lat_bc: [start.lat, lat_end],
                lat_coeffs: lat.c,
                lon_bc: [start.lon, lon.bc(t_end)],
                lon_coeffs: lon.c,
                t_end,
                jerk,
                cost,
                collides: false,
                collision_t: None,
                traj,
            });
        }
        let mut by_cost: Vec<usize> = (0..candidates.len()).collect();
        by_cost.sort_by(|&a, &b| candidates[a].cost.total_cmp(&candidates[b].cost).then(a.cmp(&b)));

        // Brake: the cheapest candidate's shape, target speed zero (constant full deceleration).
        let best = &candidates[by_cost[0]];
        let b = self.brake_decel;
        let s0 = start.lon;
        let v0 = s0.v.max(0.0);
        let stop_t = v0 / b;
        let lon_brake = move |t: f64| {
            let tt = t.min(stop_t);
            (
                s0.p + v0 * tt - 0.5 * b * tt * tt,
                (v0 - b * tt).max(0.0),
                if t < stop_t { -b } else { 0.0 },
            )
        };
        let lat = Poly { c: best.lat_coeffs };
        let mut brake_traj = self.sample(path, &lat, lon_brake, TrajKind::Brake);
        // Follow the cheapest candidate's lateral shape as a function of arc length, not time, so the
        // stopped vehicle does not slide sideways.
        for p in brake_traj.points.iter_mut() {
            p.d = interp_d_by_s(&best.traj, p.s);
            let (x, y, _) = path.to_world(p.s, p.d);
            p.x = x;
            p.y = y;
        }
        // The brake is never ranked by cost (it is the fallback), but it gets an honest one: its
        // lateral jerk plus the end-speed deviation of stopping.
        let brake_d_end = brake_traj.points.last().unwrap().d;
        let brake_jerk = lat.jerk_sq_integral(t_end);
        let brake_cost = self.cfg.k_j * brake_jerk
            + self.cfg.k_t * t_end
            + self.cfg.k_p * (v_target * v_target + brake_d_end * brake_d_end);
        let brake = Candidate {
            index: candidates.len(),
            kind: TrajKind::Brake,
            d_end: brake_d_end,
            v_end: 0.0,
            lat_bc: [start.lat, lat.bc(t_end)],
            lat_coeffs: lat.c,
            lon_bc: [
                start.lon,
                Bc {
                    p: lon_brake(t_end).0,
                    v: 0.0,
                    a: 0.0,
                },
            ],
            lon_coeffs: [s0.p, v0, -b / 2.0, 0.0, 0.0, 0.0],
            t_end,
            jerk: brake_jerk,
            cost: brake_cost,
            collides: false,
            collision_t: None,
            traj: brake_traj,
        };
        candidates.push(brake);

        let preds = self.predict(npcs, &candidates[0].traj.points[0], ego_yaw);
        for c in candidates.iter_mut() {
            c.collision_t = self.first_collision(&c.traj, &preds);
            c.collides = c.collision_t.is_some();
        }
        let baseline_action = by_cost
            .iter()
            .copied()
            .find(|&i| !candidates[i].collides)
            .unwrap_or(candidates.len() - 1);
        PlanSet {
            start,
            candidates,
            by_cost,
            baseline_action,
        }
    }

    fn sample(&self, path: &Path, lat: &Poly, lon: impl Fn(f64) -> (f64, f64, f64), kind: TrajKind) -> Trajectory {
        let dt = self.cfg.sample_dt;
        let mut points = Vec::with_capacity(self.samples + 1);
        let mut prev_s = f64::NEG_INFINITY;
        for k in 0..=self.samples {
            let t = k as f64 * dt;
            let (s_raw, s_dot_raw, s_dd) = lon(t);
            // The vehicle never reverses: a quartic that dips below zero speed is held at standstill.
            let s_dot = s_dot_raw.max(0.0);
            let s = s_raw.max(prev_s);
            prev_s = s;
            let d = lat.pos(t);
            let d_dot = lat.vel(t);
            let (x, y, pose) = path.to_world(s, d);
            let along = s_dot * (1.0 - pose.kappa * d);
            let yaw = pose.yaw + d_dot.atan2(along.max(0.5)).clamp(-0.5, 0.5);
            points.push(TrajPoint {
                t,
                x,
                y,
                yaw,
                s,
                d,
                v: along.hypot(d_dot),
                a: if s_dot_raw > 0.0 { s_dd } else { 0.0 },
                s_dot,
                d_dot,
                d_ddot: lat.acc(t),
            });
        }
        Trajectory { kind, points, dt }
    }

    /// Constant-velocity predictions of every vehicle at each sample time. Vehicles behind the ego in
    /// its own direction of travel are left to the follower, as lattice planners usually do.
    fn predict(&self, npcs: &[Npc], ego: &TrajPoint, ego_yaw: f64) -> Vec<Vec<Pred>> {
        let m = self.cfg.collision_margin;
        let dt = self.cfg.sample_dt;
        let (sn, cs) = ego_yaw.sin_cos();
        let relevant: Vec<&Npc> = npcs
            .iter()
            .filter(|n| {
                let ahead = (n.x - ego.x) * cs + (n.y - ego.y) * sn;
                let same_dir = (n.yaw - ego_yaw).cos() > 0.7;
                !(same_dir && ahead < -(self.ego_len + n.length) / 2.0)
            })
            .collect();
        (0..=self.samples)
            .map(|k| {
                let t = k as f64 * dt;
                relevant
                    .iter()
                    .map(|n| {
                        let obb = Obb::new(n.x + n.vx() * t, n.y + n.vy() * t, n.yaw, n.length, n.width).inflated(m);
                        Pred { obb, r: obb.radius() }
                    })
                    .collect()
            })
            .collect()
    }

    fn first_collision(&self, traj: &Trajectory, preds: &[Vec<Pred>]) -> Option<f64> {
        for (k, p) in traj.points.iter().enumerate().skip(1) {
            // Only the predictions are inflated: the margin is counted once.
            let eb = Obb::new(p.x, p.y, p.yaw, self.ego_len, self.ego_wid);
            let er = eb.radius();
            for q in &preds[k] {
                let (dx, dy) = (q.obb.x - p.x, q.obb.y - p.y);
                let r = er + q.r;
                if dx * dx + dy * dy <= r * r && eb.overlaps(&q.obb) {
                    return Some(p.t);
                }
            }
        }
        None
    }
}

fn interp_d_by_s(traj: &Trajectory, s: f64) -> f64 {
    let pts = &traj.points;
    match pts.iter().position(|p| p.s >= s) {
        Some(0) => pts[0].d,
        Some(k) => {
            let (a, b) = (&pts[k - 1], &pts[k]);
            if b.s > a.s {
                a.d + (s - a.s) / (b.s - a.s) * (b.d - a.d)
            } else {
                b.d
            }
        }
        None => pts.last().unwrap().d,
    }
}
