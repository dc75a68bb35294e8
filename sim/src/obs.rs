//! The observation vector the learner sees (paper section IV.B.1).
//!
//! Layout (default 19 numbers): `[ego, left_1..left_L, right_1..right_R]`. Every vehicle slot is
//! `x, y, vx, vy` in world coordinates (and its longitudinal acceleration, with `vehicle_accel`); the ego slot adds its heading as `cos ψ, sin ψ` (the paper's
//! state has headings; a stopped ego's velocity carries none, and a single angle would wrap at the
//! westward heading the turn ends on) and the share of `stuck_time` it has been stopped (the stuck
//! rule ends episodes on it, so without it the state is not Markov: a learner cannot tell a car that
//! just stopped from one about to time out). Every number is mapped into [0, 1] by the fixed bounds of
//! `ObsConfig` (`(value - lo) / (hi - lo)`, clipped; cos and sin by `(v + 1) / 2`). Left slots hold eastbound vehicles (arriving from the ego's
//! left) that have not yet passed the ego's crossing, nearest to the ego first; right slots hold
//! westbound vehicles that have not yet passed the ego (or the junction, whichever is further west),
//! nearest first. **Empty slots** hold a parked phantom at the far end of that approach: left slots
//! `x = x_range.lo, y = -w/2, vx = vy = 0`, right slots `x = x_range.hi, y = +w/2, vx = vy = 0`, so an
//! empty slot reads as "nothing coming" to both the network and the training-count estimator.

use crate::config::{Config, Range};
use crate::map::{Approach, Map};
use crate::world::World;

fn norm(v: f64, r: Range) -> f32 {
    (((v - r.0) / (r.1 - r.0)).clamp(0.0, 1.0)) as f32
}

fn push_slot(out: &mut Vec<f32>, cfg: &Config, x: f64, y: f64, vx: f64, vy: f64) {
    let o = &cfg.obs;
    out.push(norm(x, o.x_range));
    out.push(norm(y, o.y_range));
    out.push(norm(vx, o.v_range));
    out.push(norm(vy, o.v_range));
}

/// A vehicle slot: [`push_slot`], then the acceleration when `vehicle_accel` is on.
#[allow(clippy::too_many_arguments)]
fn push_vehicle(out: &mut Vec<f32>, cfg: &Config, x: f64, y: f64, vx: f64, vy: f64, acc: f64) {
    push_slot(out, cfg, x, y, vx, vy);
    if cfg.obs.vehicle_accel {
        out.push(norm(acc, cfg.obs.a_range));
    }
}

/// Per observation number, the affine map `a·x + b` from its [0, 1] box coordinate to network
/// input units: positions in tens of metres, velocities in units of 5 m/s, cos ψ and sin ψ in
/// [−1, 1], the stopped share unchanged. The box coordinates suit the count table (cells are a tenth
/// of each range), but they squeeze a metre into 1/180 of the input range, finer than a freshly
/// initialised network resolves in a training budget; whether a car is in front of the ego or a
/// lane-width away is the whole decision.
pub fn input_affine(cfg: &Config) -> Vec<[f32; 2]> {
    let o = &cfg.obs;
    let lin = |r: Range, unit: f64| [((r.1 - r.0) / unit) as f32, (r.0 / unit) as f32];
    let slot = |v: &mut Vec<[f32; 2]>| {
        v.push(lin(o.x_range, 10.0));
        v.push(lin(o.y_range, 10.0));
        v.push(lin(o.v_range, 5.0));
        v.push(lin(o.v_range, 5.0));
    };
    let mut v = Vec::new();
    slot(&mut v);
    v.push([2.0, -1.0]);
    v.push([2.0, -1.0]);
    v.push([1.0, 0.0]);
    for _ in 0..o.left_slots + o.right_slots {
        slot(&mut v);
        if o.vehicle_accel {
            v.push(lin(o.a_range, 2.5));
        }
    }
    v
}

/// Write the observation of `world` into `out` (cleared first); `stopped_time` is how long (s) the
/// ego has been below the stuck speed.
pub fn observe(world: &World, stopped_time: f64, out: &mut Vec<f32>) {
    let cfg = &world.cfg;
    let map: &Map = &world.map;
    let w = map.lane_width;
    let e = &world.ego;
    out.clear();
    push_slot(out, cfg, e.x, e.y, e.v * e.yaw.cos(), e.v * e.yaw.sin());
    out.push(((e.yaw.cos() + 1.0) / 2.0) as f32);
    out.push(((e.yaw.sin() + 1.0) / 2.0) as f32);
    out.push((stopped_time / cfg.sim.stuck_time).clamp(0.0, 1.0) as f32);

    let dist2 = |x: f64, y: f64| (x - e.x).powi(2) + (y - e.y).powi(2);
    let mut left: Vec<(f64, usize)> = Vec::new();
    let mut right: Vec<(f64, usize)> = Vec::new();
    for (i, n) in world.npcs.iter().enumerate() {
        let route = &map.routes[n.route];
        let turned = route.turn.is_some_and(|(_, t1)| n.s >= t1);
        if turned {
            continue;
        }
        match route.approach {
            Approach::FromLeft if n.x < w / 2.0 + w => left.push((dist2(n.x, n.y), i)),
            Approach::FromRight if n.x > e.x.min(-w) => right.push((dist2(n.x, n.y), i)),
            _ => {}
        }
    }
    left.sort_by(|a, b| a.0.total_cmp(&b.0));
    right.sort_by(|a, b| a.0.total_cmp(&b.0));
    for k in 0..cfg.obs.left_slots {
        match left.get(k) {
            Some(&(_, i)) => {
                let n = &world.npcs[i];
                push_vehicle(out, cfg, n.x, n.y, n.vx(), n.vy(), n.acc);
            }
            None => push_vehicle(out, cfg, cfg.obs.x_range.0, -w / 2.0, 0.0, 0.0, 0.0),
        }
    }
    for k in 0..cfg.obs.right_slots {
        match right.get(k) {
            Some(&(_, i)) => {
                let n = &world.npcs[i];
                push_vehicle(out, cfg, n.x, n.y, n.vx(), n.vy(), n.acc);
            }
            None => push_vehicle(out, cfg, cfg.obs.x_range.1, w / 2.0, 0.0, 0.0, 0.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::EGO_DIMS;

    #[test]
    fn vehicle_accel_adds_one_number_per_slot() {
        let mut cfg = Config::default();
        cfg.obs.vehicle_accel = true;
        assert_eq!(cfg.obs_dim(), EGO_DIMS + 5 * 3);
        assert_eq!(input_affine(&cfg).len(), cfg.obs_dim());
        let sc = crate::Scenario::new(cfg.clone());
        let mut ep = sc.episode(3);
        let mut obs = Vec::new();
        let mut seen_braking = false;
        for _ in 0..80 {
            ep.observation(&mut obs);
            assert_eq!(obs.len(), cfg.obs_dim());
            // Each slot's fifth number is its vehicle's acceleration mapped from a_range.
            for (k, n) in obs[EGO_DIMS..].chunks_exact(5).enumerate() {
                assert!((0.0..=1.0).contains(&n[4]), "slot {k}: {n:?}");
            }
            let zero = ((0.0 - cfg.obs.a_range.0) / (cfg.obs.a_range.1 - cfg.obs.a_range.0)) as f32;
            seen_braking |= obs[EGO_DIMS..].chunks_exact(5).any(|n| n[4] < zero - 0.01);
            if ep.outcome().is_some() {
                break;
            }
            let a = ep.baseline_action();
            ep.step(a).unwrap();
        }
        assert!(seen_braking, "some vehicle slowed down in 8 s of traffic");
        // Off (the default), the slots keep their four numbers.
        assert_eq!(Config::default().obs_dim(), EGO_DIMS + 4 * 3);
    }

    #[test]
    fn input_affine_maps_the_box_back_to_physical_units() {
        let cfg = Config::default();
        let m = input_affine(&cfg);
        assert_eq!(m.len(), cfg.obs_dim());
        let at = |k: usize, v: f32| m[k][0] * v + m[k][1];
        let o = &cfg.obs;
        // Ego x: box 0 and 1 are the range ends, in tens of metres.
        assert!((at(0, 0.0) - (o.x_range.0 / 10.0) as f32).abs() < 1e-5);
        assert!((at(0, 1.0) - (o.x_range.1 / 10.0) as f32).abs() < 1e-5);
        // cos ψ stored as (c + 1) / 2 comes back as c.
        assert!((at(4, 0.0) + 1.0).abs() < 1e-6 && (at(4, 1.0) - 1.0).abs() < 1e-6);
        // Stopped share unchanged; the first vehicle slot's speed in units of 5 m/s.
        assert_eq!(m[6], [1.0, 0.0]);
        assert!((at(EGO_DIMS + 2, 1.0) - (o.v_range.1 / 5.0) as f32).abs() < 1e-5);
    }
}
