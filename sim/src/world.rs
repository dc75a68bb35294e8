//! The simulated world: traffic vehicles driven by IDM along their routes, the ego on a kinematic
//! bicycle model tracked by PID + Pure Pursuit, spawning, and ground-truth collision checks.
//!
//! **Invariant**: a `World` is a pure function of (config, seed, the ego's trajectory choices). All
//! randomness comes from its own seeded ChaCha generator, which is cloned with it, so a clone predicts
//! the true future exactly (the oracle relies on this).

use crate::config::Config;
use crate::control::{pure_pursuit, Bicycle, BicycleLimits, SpeedPid};
use crate::geom::{wrap_angle, Obb};
use crate::map::{Approach, Map, EAST_RIGHT, EAST_STRAIGHT, WEST_LEFT, WEST_STRAIGHT};
use crate::traj::Trajectory;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// Per-vehicle driver parameters (IDM) drawn at spawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Driver {
    pub desired_speed: f64,
    pub time_headway: f64,
    pub min_gap: f64,
    pub accel: f64,
    pub comfort_brake: f64,
    /// Drawn from `traffic.ignore_ego_prob`; `ignores_ego` was decided with it at spawn.
    pub ignore_prob: f64,
    pub ignores_ego: bool,
    /// Forward corridor it reacts to: `lookahead_time` s of travel, at least `min_lookahead` m.
    pub lookahead_time: f64,
    pub min_lookahead: f64,
}

/// A surrounding vehicle.
#[derive(Clone, Debug, PartialEq)]
pub struct Npc {
    pub id: u32,
    pub route: usize,
    pub s: f64,
    pub v: f64,
    pub acc: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
    pub driver: Driver,
}

impl Npc {
    pub fn obb(&self) -> Obb {
        Obb::new(self.x, self.y, self.yaw, self.length, self.width)
    }
    pub fn vx(&self) -> f64 {
        self.v * self.yaw.cos()
    }
    pub fn vy(&self) -> f64 {
        self.v * self.yaw.sin()
    }
}

/// The ego vehicle's physical and controller state.
#[derive(Clone, Debug, PartialEq)]
pub struct Ego {
    /// Footprint centre.
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    /// Last applied longitudinal acceleration.
    pub acc: f64,
    pub steer: f64,
    /// Arc length of the projection on the ego reference path, and the signed lateral offset.
    pub s: f64,
    pub d: f64,
    pid: SpeedPid,
}

/// What ended a step, if anything.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Event {
    None,
    Collision { npc: u32 },
    Goal,
}

#[derive(Clone, Debug)]
pub struct World {
    pub cfg: Arc<Config>,
    pub map: Arc<Map>,
    limits: BicycleLimits,
    rng: ChaCha8Rng,
    pub time: f64,
    pub ego: Ego,
    pub npcs: Vec<Npc>,
    next_spawn: [f64; 2],
    next_id: u32,
}

fn uniform(rng: &mut ChaCha8Rng, r: crate::config::Range) -> f64 {
    if r.1 > r.0 {
        rng.gen_range(r.0..r.1)
    } else {
        r.0
    }
}

impl World {
    /// A fresh episode: the ego somewhere on the stem, traffic already flowing on both approaches.
    pub fn new(cfg: Arc<Config>, map: Arc<Map>, seed: u64) -> World {
        let mut w = World::new_empty(cfg, map, seed);
        let start_s = w.map.ego_s_entry - uniform(&mut w.rng, w.cfg.ego.start_distance);
        let v0 = uniform(&mut w.rng, w.cfg.ego.start_speed);
        w.place_ego(start_s, v0);
        w.next_spawn = [0.0; 2];
        w.populate(Approach::FromLeft);
        w.populate(Approach::FromRight);
        w
    }

    /// Put the ego on its reference path at arc length `s`, heading along it, at speed `v`.
    fn place_ego(&mut self, s: f64, v: f64) {
        let p = self.map.ego_path.pose(s);
        (self.ego.x, self.ego.y, self.ego.yaw, self.ego.v, self.ego.s) = (p.x, p.y, p.yaw, v, s);
    }

    /// The ego at the stem's start, no traffic, no spawning.
    fn new_empty(cfg: Arc<Config>, map: Arc<Map>, seed: u64) -> World {
        let rng = ChaCha8Rng::seed_from_u64(seed);
        let p = map.ego_path.pose(0.0);
        let ego = Ego {
            x: p.x,
            y: p.y,
            yaw: p.yaw,
            v: 0.0,
            acc: 0.0,
            steer: 0.0,
            s: 0.0,
            d: 0.0,
            pid: SpeedPid::new(cfg.ego.pid_kp, cfg.ego.pid_ki, cfg.ego.pid_kd),
        };
        let limits = BicycleLimits {
            wheelbase: cfg.ego.wheelbase,
            max_accel: cfg.ego.max_accel,
            max_brake: cfg.ego.max_brake,
            max_steer: cfg.ego.max_steer,
            max_steer_rate: cfg.ego.max_steer_rate,
        };
        World {
            limits,
            cfg,
            map,
            rng,
            time: 0.0,
            ego,
            npcs: Vec::new(),
            next_spawn: [f64::INFINITY; 2],
            next_id: 0,
        }
    }

    /// A case-library episode: the ego at rest `ego_start` m before the near lane's centre, the
    /// case's vehicles where the case puts them, each with the library's fixed driver, no spawning.
    pub fn from_case(cfg: Arc<Config>, map: Arc<Map>, lib: &crate::cases::CaseLibrary, case: usize) -> World {
        let mut w = World::new_empty(cfg, map, case as u64);
        let wd = w.map.lane_width;
        w.place_ego(w.map.ego_s_entry + wd / 2.0 - w.cfg.scenario.ego_start, 0.0);
        let d = &lib.driver;
        let r_main = w.cfg.traffic.road_half_length;
        for v in &lib.cases[case].vehicles {
            let (route, s) = match v.side {
                crate::cases::Side::Left => (
                    if v.turn { EAST_RIGHT } else { EAST_STRAIGHT },
                    r_main + wd / 2.0 - v.offset,
                ),
                crate::cases::Side::Right => (
                    if v.turn { WEST_LEFT } else { WEST_STRAIGHT },
                    r_main - wd / 2.0 - v.offset,
                ),
            };
            let driver = Driver {
                desired_speed: v.desired_speed.unwrap_or(d.desired_speed),
                time_headway: d.time_headway,
                min_gap: d.min_gap,
                accel: d.accel,
                comfort_brake: d.comfort_brake,
                ignore_prob: 0.0,
                ignores_ego: false,
                lookahead_time: d.lookahead_time,
                min_lookahead: d.min_lookahead,
            };
            let mut npc = Npc {
                id: w.next_id,
                route,
                s,
                v: v.speed,
                acc: 0.0,
                x: 0.0,
                y: 0.0,
                yaw: 0.0,
                length: d.vehicle_length,
                width: w.cfg.traffic.vehicle_width,
                driver,
            };
            w.next_id += 1;
            w.update_pose(&mut npc);
            w.npcs.push(npc);
        }
        w
    }

    fn approach_idx(a: Approach) -> usize {
        match a {
            Approach::FromLeft => 0,
            Approach::FromRight => 1,
        }
    }

    /// Place vehicles along one approach as if traffic had been flowing: walk upstream from a random
    /// point past the junction with drawn time gaps, then schedule the next arrival consistently.
    fn populate(&mut self, a: Approach) {
        let tc = self.cfg.traffic.clone();
        let lane_len = self.map.routes[straight_route(a)].path.length();
        let mut s = tc.road_half_length + 30.0 - uniform(&mut self.rng, tc.spawn_headway) * tc.desired_speed.1;
        let mut last: Option<(f64, f64)> = None;
        while s >= 0.0 && s < lane_len {
            let mut npc = self.draw_vehicle(a, s);
            if let Some(turn) = self.map.routes[npc.route].turn {
                if s > turn.0 {
                    // Already past the turn's start: it is one of the straight-going vehicles.
                    npc.route = straight_route(a);
                }
            }
            npc.v = npc.driver.desired_speed.min(self.turn_limited_speed(&npc));
            self.update_pose(&mut npc);
            last = Some((s, npc.v));
            let gap = uniform(&mut self.rng, tc.spawn_headway) * npc.v.max(1.0);
            self.npcs.push(npc);
            s -= gap.max(npc_min_spacing(&tc));
        }
        let h = uniform(&mut self.rng, tc.spawn_headway);
        self.next_spawn[Self::approach_idx(a)] = match last {
            Some((s, v)) => (h - s / v.max(1.0)).max(0.0),
            None => h * self.rng.gen::<f64>(),
        };
    }

    fn draw_vehicle(&mut self, a: Approach, s: f64) -> Npc {
        let tc = &self.cfg.traffic;
        let (turn_p, straight, turning) = match a {
            Approach::FromLeft => (tc.turn_prob_eastbound, EAST_STRAIGHT, EAST_RIGHT),
            Approach::FromRight => (tc.turn_prob_westbound, WEST_STRAIGHT, WEST_LEFT),
        };
        let route = if self.rng.gen::<f64>() < turn_p {
            turning
        } else {
            straight
        };
        let ignore_prob = uniform(&mut self.rng, tc.ignore_ego_prob);
        let driver = Driver {
            desired_speed: uniform(&mut self.rng, tc.desired_speed),
            time_headway: uniform(&mut self.rng, tc.time_headway),
            min_gap: uniform(&mut self.rng, tc.min_gap),
            accel: uniform(&mut self.rng, tc.accel),
            comfort_brake: uniform(&mut self.rng, tc.comfort_brake),
            ignore_prob,
            ignores_ego: self.rng.gen::<f64>() < ignore_prob,
            lookahead_time: tc.lookahead_time,
            min_lookahead: tc.min_lookahead,
        };
        let length = uniform(&mut self.rng, tc.vehicle_length);
        let id = self.next_id;
        self.next_id += 1;
        Npc {
            id,
            route,
            s,
            v: driver.desired_speed,
            acc: 0.0,
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            length,
            width: tc.vehicle_width,
            driver,
        }
    }

    fn update_pose(&self, n: &mut Npc) {
        let p = self.map.routes[n.route].path.pose(n.s);
        n.x = p.x;
        n.y = p.y;
        n.yaw = p.yaw;
    }

    /// The speed a vehicle wants at its position: its desired speed, lowered ahead of and inside a
    /// turn so that it can brake comfortably to the turn speed.
    fn turn_limited_speed(&self, n: &Npc) -> f64 {
        let r = &self.map.routes[n.route];
        match r.turn {
            Some((t0, t1)) if n.s < t1 => {
                let dist = (t0 - n.s).max(0.0);
                (r.turn_speed * r.turn_speed + 2.0 * n.driver.comfort_brake * dist).sqrt()
            }
            _ => f64::INFINITY,
        }
    }

    pub fn ego_obb(&self) -> Obb {
        Obb::new(
            self.ego.x,
            self.ego.y,
            self.ego.yaw,
            self.cfg.ego.length,
            self.cfg.ego.width,
        )
    }

    /// Nearest obstacle in `n`'s forward corridor: (gap in metres, its speed along the route).
    fn leader(&self, i: usize) -> Option<(f64, f64)> {
        let n = &self.npcs[i];
        let path = &self.map.routes[n.route].path;
        let look = n.driver.min_lookahead.max(n.v * n.driver.lookahead_time);
        let mut best: Option<(f64, f64)> = None;
        let mut consider = |px: f64, py: f64, yaw: f64, v: f64, len: f64, wid: f64, any_heading: bool| {
            let (dx, dy) = (px - n.x, py - n.y);
            let reach = look + len + n.length;
            if dx * dx + dy * dy > reach * reach {
                return;
            }
            let (s, d) = path.project(px, py, n.s, n.s + look + len);
            if s <= n.s + 1e-6 {
                // Behind or beside: not in the forward corridor.
                if (dx * n.yaw.cos() + dy * n.yaw.sin()) <= 0.0 {
                    return;
                }
            }
            if d.abs() > (wid + n.width) / 2.0 + 0.2 {
                return;
            }
            let rel = wrap_angle(yaw - path.pose(s).yaw);
            if !any_heading && rel.abs() > std::f64::consts::FRAC_PI_3 {
                // Crossing traffic vehicles do not block each other (only the ego is yielded to).
                return;
            }
            let gap = s - n.s - (len + n.length) / 2.0;
            let along = v * rel.cos();
            if best.is_none_or(|(g, _)| gap < g) {
                best = Some((gap, along));
            }
        };
        for (j, o) in self.npcs.iter().enumerate() {
            if j != i {
                consider(o.x, o.y, o.yaw, o.v, o.length, o.width, false);
            }
        }
        if !n.driver.ignores_ego {
            let e = &self.ego;
            let ec = &self.cfg.ego;
            // The ego's centre and its front bumper: a nose poking into the lane is seen.
            consider(e.x, e.y, e.yaw, e.v, ec.length, ec.width, true);
            let (fx, fy) = (e.x + e.yaw.cos() * ec.length * 0.4, e.y + e.yaw.sin() * ec.length * 0.4);
            consider(fx, fy, e.yaw, e.v, ec.length * 0.2, ec.width, true);
        }
        best
    }

    fn idm_accel(&self, i: usize) -> f64 {
        let n = &self.npcs[i];
        let dr = &n.driver;
        let v_des = dr.desired_speed.min(self.turn_limited_speed(n)).max(0.1);
        let ratio = n.v / v_des;
        let mut a = dr.accel * (1.0 - ratio.powi(4));
        if n.v > v_des {
            a = a.max(-dr.comfort_brake);
        }
        if let Some((gap, lv)) = self.leader(i) {
            if gap <= 0.1 {
                return -self.cfg.traffic.max_brake;
            }
            let dv = n.v - lv;
            let s_star =
                dr.min_gap + (n.v * dr.time_headway + n.v * dv / (2.0 * (dr.accel * dr.comfort_brake).sqrt())).max(0.0);
            a -= dr.accel * (s_star / gap).powi(2);
        }
        a.clamp(-self.cfg.traffic.max_brake, dr.accel)
    }

    fn spawn(&mut self, dt: f64) {
        for a in [Approach::FromLeft, Approach::FromRight] {
            let k = Self::approach_idx(a);
            if self.time + dt < self.next_spawn[k] {
                continue;
            }
            let tc = &self.cfg.traffic;
            let starts = [straight_route(a), turning_route(a)];
            let blocked = self
                .npcs
                .iter()
                .any(|n| starts.contains(&n.route) && n.s - n.length < npc_min_spacing(tc));
            if blocked {
                self.next_spawn[k] = self.time + dt + 0.5;
                continue;
            }
            let mut npc = self.draw_vehicle(a, 0.0);
            // Enter no faster than the vehicle ahead on this approach allows.
            if let Some(ahead) = self
                .npcs
                .iter()
                .filter(|n| starts.contains(&n.route))
                .min_by(|a, b| a.s.total_cmp(&b.s))
            {
                if ahead.s < 40.0 {
                    npc.v = npc.v.min(ahead.v + 1.0);
                }
            }
            self.update_pose(&mut npc);
            self.npcs.push(npc);
            let h = uniform(&mut self.rng, self.cfg.traffic.spawn_headway);
            self.next_spawn[k] = self.time + dt + h;
        }
    }

    /// Advance traffic and ego by one physics step of `dt`, the ego tracking `traj` at `tau` seconds
    /// after it was planned. Returns the first event.
    fn physics_step(&mut self, traj: &Trajectory, tau: f64, dt: f64) -> Event {
        let accs: Vec<f64> = (0..self.npcs.len()).map(|i| self.idm_accel(i)).collect();
        for (i, a) in accs.into_iter().enumerate() {
            let n = &mut self.npcs[i];
            let v1 = (n.v + a * dt).max(0.0);
            // Exact distance when the vehicle comes to rest inside the step.
            n.s += if v1 == 0.0 && a < 0.0 {
                (n.v * n.v / (-2.0 * a)).min(n.v * dt)
            } else {
                0.5 * (n.v + v1) * dt
            };
            n.v = v1;
            n.acc = a;
        }
        let mut npcs = std::mem::take(&mut self.npcs);
        npcs.retain(|n| n.s < self.map.routes[n.route].path.length());
        for n in npcs.iter_mut() {
            self.update_pose(n);
        }
        self.npcs = npcs;
        self.spawn(dt);
        self.ego_step(traj, tau, dt);
        let eb = self.ego_obb();
        for n in &self.npcs {
            if eb.overlaps(&n.obb()) {
                return Event::Collision { npc: n.id };
            }
        }
        if self.ego.s >= self.map.ego_s_goal {
            return Event::Goal;
        }
        Event::None
    }

    /// PID on speed and Pure Pursuit on the trajectory's Frenet curve, then the kinematic bicycle.
    fn ego_step(&mut self, traj: &Trajectory, tau: f64, dt: f64) {
        let ec = &self.cfg.ego;
        let e = &mut self.ego;
        let (v_ref, a_ff) = traj.speed_at(tau + dt);
        let mut a_cmd = e.pid.command(v_ref, a_ff, e.v, dt);
        if v_ref < 0.05 && (traj.is_brake() || e.v < 0.5) {
            // Target speed zero: brake firmly and hold still rather than creep.
            a_cmd = -ec.max_brake;
            e.pid.reset();
        }
        let ld = ec.min_lookahead.max(ec.lookahead_gain * e.v);
        let (tx, ty) = traj.pursuit_point(&self.map.ego_path, e.s + ld);
        let steer = pure_pursuit(e.x, e.y, e.yaw, ec.wheelbase, tx, ty);
        let mut b = Bicycle {
            x: e.x,
            y: e.y,
            yaw: e.yaw,
            v: e.v,
            steer: e.steer,
        };
        e.acc = b.step(a_cmd, steer, &self.limits, dt);
        (e.x, e.y, e.yaw, e.v, e.steer) = (b.x, b.y, b.yaw, b.v, b.steer);
        let (s, d) = self.map.ego_path.project(e.x, e.y, e.s - 2.0, e.s + 4.0);
        e.s = s;
        e.d = d;
    }

    /// One decision interval: `substeps` physics steps with the ego tracking `traj` from `tau`.
    pub fn advance(&mut self, traj: &Trajectory, tau: f64) -> Event {
        let sub = self.cfg.sim.substeps;
        let dt = self.cfg.sim.decision_dt / sub as f64;
        for k in 0..sub {
            let ev = self.physics_step(traj, tau + k as f64 * dt, dt);
            self.time += dt;
            if ev != Event::None {
                return ev;
            }
        }
        Event::None
    }

    /// Feed every bit of the state into a hash (episode fingerprints for determinism checks).
    pub fn hash_into(&self, h: &mut u64) {
        let mut mix = |v: u64| {
            *h ^= v;
            *h = h.wrapping_mul(0x100000001b3);
        };
        let e = &self.ego;
        for v in [e.x, e.y, e.yaw, e.v, e.steer, self.time] {
            mix(v.to_bits());
        }
        for n in &self.npcs {
            mix(n.id as u64);
            mix(n.s.to_bits());
            mix(n.v.to_bits());
        }
    }
}

fn straight_route(a: Approach) -> usize {
    match a {
        Approach::FromLeft => EAST_STRAIGHT,
        Approach::FromRight => WEST_STRAIGHT,
    }
}

fn turning_route(a: Approach) -> usize {
    match a {
        Approach::FromLeft => EAST_RIGHT,
        Approach::FromRight => WEST_LEFT,
    }
}

/// Smallest bumper-to-bumper spacing at which a new vehicle may enter behind another.
fn npc_min_spacing(tc: &crate::config::TrafficConfig) -> f64 {
    tc.min_gap.1 + tc.vehicle_length.1 + 2.0
}

/// Test-only hooks for the traffic model's unit tests.
#[cfg(test)]
impl World {
    pub(crate) fn test_idm(&self, i: usize) -> f64 {
        self.idm_accel(i)
    }
    pub(crate) fn stop_spawning(&mut self) {
        self.next_spawn = [f64::INFINITY; 2];
    }
    pub(crate) fn test_vehicle(&mut self, route: usize, s: f64, v: f64, driver: Driver) -> Npc {
        let a = self.map.routes[route].approach;
        let mut n = self.draw_vehicle(a, s);
        n.route = route;
        n.v = v;
        n.length = 4.5;
        n.driver = driver;
        self.update_pose(&mut n);
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::Scenario;

    fn driver(v0: f64) -> Driver {
        Driver {
            desired_speed: v0,
            time_headway: 1.5,
            min_gap: 2.0,
            accel: 1.5,
            comfort_brake: 2.0,
            ignore_prob: 0.0,
            ignores_ego: false,
            lookahead_time: 4.0,
            min_lookahead: 25.0,
        }
    }

    fn long_road() -> Scenario {
        let mut cfg = Config::default();
        cfg.traffic.road_half_length = 1500.0;
        cfg.validate().unwrap();
        Scenario::new(cfg)
    }

    /// An episode with no traffic and no spawning; the ego parked far down the stem.
    fn empty(sc: &Scenario) -> crate::episode::Episode {
        let mut ep = sc.episode(1);
        ep.world.npcs.clear();
        ep.world.stop_spawning();
        ep
    }

    fn run_traffic(ep: &mut crate::episode::Episode, seconds: f64) {
        let brake = ep.plan().candidates.last().unwrap().traj.clone();
        let steps = (seconds / ep.world.cfg.sim.decision_dt).round() as usize;
        for _ in 0..steps {
            ep.world.advance(&brake, 10.0);
        }
    }

    #[test]
    fn idm_free_road() {
        let sc = long_road();
        let mut ep = empty(&sc);
        let n = ep.world.test_vehicle(WEST_STRAIGHT, 5.0, 0.0, driver(10.0));
        ep.world.npcs.push(n);
        // From standstill the free-road acceleration is the maximum acceleration.
        assert!((ep.world.test_idm(0) - 1.5).abs() < 1e-12);
        ep.world.npcs[0].v = 5.0;
        let want = 1.5 * (1.0 - 0.5f64.powi(4));
        assert!((ep.world.test_idm(0) - want).abs() < 1e-12);
        ep.world.npcs[0].v = 0.0;
        run_traffic(&mut ep, 60.0);
        let v = ep.world.npcs[0].v;
        assert!((v - 10.0).abs() < 0.2 && v <= 10.0 + 1e-9, "free-road speed {v}");
    }

    #[test]
    fn idm_equilibrium_gap() {
        let sc = long_road();
        let mut ep = empty(&sc);
        let v = 6.0;
        let d = driver(10.0);
        let s_eq = (d.min_gap + v * d.time_headway) / (1.0 - (v / 10.0f64).powi(4)).sqrt();
        let leader = ep.world.test_vehicle(WEST_STRAIGHT, 200.0, v, driver(v));
        let follower = ep.world.test_vehicle(WEST_STRAIGHT, 200.0 - 4.5 - s_eq, v, d);
        ep.world.npcs.push(leader);
        ep.world.npcs.push(follower);
        assert!(
            ep.world.test_idm(1).abs() < 1e-9,
            "at equilibrium: {}",
            ep.world.test_idm(1)
        );
        ep.world.npcs[1].s -= 1.0;
        assert!(ep.world.test_idm(1) > 0.0, "a larger gap accelerates");
        ep.world.npcs[1].s += 2.0;
        assert!(ep.world.test_idm(1) < 0.0, "a smaller gap brakes");
        // Start far behind and slow: the gap converges to the equilibrium.
        ep.world.npcs[1].s = 120.0;
        ep.world.npcs[1].v = 2.0;
        run_traffic(&mut ep, 90.0);
        let (l, f) = (&ep.world.npcs[0], &ep.world.npcs[1]);
        let gap = l.s - f.s - 4.5;
        assert!((gap - s_eq).abs() < 0.05 * s_eq, "gap {gap} vs equilibrium {s_eq}");
        assert!((f.v - v).abs() < 0.05, "follower speed {}", f.v);
    }

    #[test]
    fn vehicles_yield_to_the_ego_unless_they_ignore_it() {
        let sc = Scenario::new(Config::default());
        for ignores in [false, true] {
            let mut ep = empty(&sc);
            // Park the ego across the eastbound lane, 25 m ahead of an eastbound car at 8 m/s.
            let p = sc.map.ego_path.pose(sc.map.ego_s_entry + 2.0);
            let e = &mut ep.world.ego;
            (e.x, e.y, e.yaw, e.v) = (p.x, p.y, p.yaw, 0.0);
            let mut d = driver(8.0);
            d.ignores_ego = ignores;
            let n = ep
                .world
                .test_vehicle(EAST_STRAIGHT, sc.cfg.traffic.road_half_length + p.x - 25.0, 8.0, d);
            ep.world.npcs.push(n);
            let brake = ep.plan().candidates.last().unwrap().traj.clone();
            let mut hit = false;
            for _ in 0..60 {
                if let Event::Collision { .. } = ep.world.advance(&brake, 10.0) {
                    hit = true;
                    break;
                }
            }
            assert_eq!(hit, ignores, "ignores_ego = {ignores}");
        }
    }
}
