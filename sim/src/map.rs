//! The T-junction: an east-west main road (one lane each way, right-hand traffic) and a stem from the
//! south. Builds the ego's left-turn reference path and the traffic routes.
//!
//! World frame: x east, y north, origin at the junction centre. With lane width `w`, the eastbound lane
//! runs along y = -w/2, the westbound lane along y = +w/2, the stem's northbound lane along x = +w/2 and
//! its southbound lane along x = -w/2.

use crate::config::Config;
use crate::path::{arc_pts, line_pts, Path};
use std::f64::consts::{FRAC_PI_2, PI};

/// Which main-road approach a traffic route starts on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Approach {
    /// Eastbound, arriving from the ego's left (nearest lane to the ego).
    FromLeft,
    /// Westbound, arriving from the ego's right (the lane the ego turns into).
    FromRight,
}

/// One traffic route: a path, where it turns and how fast it can take the turn.
#[derive(Clone, Debug)]
pub struct Route {
    pub name: &'static str,
    pub path: Path,
    pub approach: Approach,
    /// Arc-length interval of the turn, if the route turns.
    pub turn: Option<(f64, f64)>,
    /// Speed (m/s) the turn is taken at (lateral acceleration limit).
    pub turn_speed: f64,
}

/// Static geometry shared by every episode of one config.
#[derive(Clone, Debug)]
pub struct Map {
    pub lane_width: f64,
    /// The ego's left-turn reference path (a smooth spline).
    pub ego_path: Path,
    /// Arc length on `ego_path` where the main road's southern edge (y = -w) is crossed.
    pub ego_s_entry: f64,
    /// Arc length on `ego_path` of the goal.
    pub ego_s_goal: f64,
    pub routes: Vec<Route>,
}

/// Route indices (the order of [`Map::routes`]).
pub const EAST_STRAIGHT: usize = 0;
pub const EAST_RIGHT: usize = 1;
pub const WEST_STRAIGHT: usize = 2;
pub const WEST_LEFT: usize = 3;

const STEP: f64 = 1.0;
const DS: f64 = 0.2;

impl Map {
    pub fn new(cfg: &Config) -> Map {
        let w = cfg.sim.lane_width;
        let r_main = cfg.traffic.road_half_length;
        let stem = r_main; // the stem is as long as each main-road arm
        let big = 1.5 * w; // radius of the left turns
        let small = w; // radius of the right turn

        // Ego: north on the stem, a left arc around (-w, -w), west on the westbound lane.
        let mut pts = line_pts((w / 2.0, -stem), (w / 2.0, -w), STEP);
        pts.extend(arc_pts((-w, -w), big, 0.0, FRAC_PI_2, 0.5));
        pts.extend(line_pts((-w, w / 2.0), (-r_main, w / 2.0), STEP));
        pts.push((-r_main, w / 2.0));
        let ego_path = Path::spline_through(&pts, 0.1);
        let ego_s_entry = stem - w;
        let ego_s_goal = ego_path
            .project(-w - cfg.sim.goal_distance, w / 2.0, 0.0, ego_path.length())
            .0;

        let v_big = (cfg.traffic.turn_lat_accel * big).sqrt();
        let v_small = (cfg.traffic.turn_lat_accel * small).sqrt();

        let mut routes = Vec::with_capacity(4);
        // Eastbound straight.
        let p = line_pts((-r_main, -w / 2.0), (r_main, -w / 2.0), STEP);
        routes.push(finish(
            "east_straight",
            p,
            (r_main, -w / 2.0),
            Approach::FromLeft,
            None,
            0.0,
        ));
        // Eastbound right turn into the stem's southbound lane: arc around (-w/2 - r, -w/2 - r).
        let c = (-w / 2.0 - small, -w / 2.0 - small);
        let mut p = line_pts((-r_main, -w / 2.0), (c.0, -w / 2.0), STEP);
        let t0 = r_main + c.0;
        p.extend(arc_pts(c, small, FRAC_PI_2, 0.0, 0.5));
        let t1 = t0 + small * FRAC_PI_2;
        p.extend(line_pts((-w / 2.0, c.1), (-w / 2.0, -stem), STEP));
        routes.push(finish(
            "east_right",
            p,
            (-w / 2.0, -stem),
            Approach::FromLeft,
            Some((t0, t1)),
            v_small,
        ));
        // Westbound straight.
        let p = line_pts((r_main, w / 2.0), (-r_main, w / 2.0), STEP);
        routes.push(finish(
            "west_straight",
            p,
            (-r_main, w / 2.0),
            Approach::FromRight,
            None,
            0.0,
        ));
        // Westbound left turn into the stem: arc around (big - w/2, w/2 - big), crossing the ego's path.
        let c = (big - w / 2.0, w / 2.0 - big);
        let mut p = line_pts((r_main, w / 2.0), (c.0, w / 2.0), STEP);
        let t0 = r_main - c.0;
        p.extend(arc_pts(c, big, FRAC_PI_2, PI, 0.5));
        let t1 = t0 + big * FRAC_PI_2;
        p.extend(line_pts((-w / 2.0, c.1), (-w / 2.0, -stem), STEP));
        routes.push(finish(
            "west_left",
            p,
            (-w / 2.0, -stem),
            Approach::FromRight,
            Some((t0, t1)),
            v_big,
        ));

        Map {
            lane_width: w,
            ego_path,
            ego_s_entry,
            ego_s_goal,
            routes,
        }
    }
}

fn finish(
    name: &'static str,
    mut pts: Vec<(f64, f64)>,
    end: (f64, f64),
    approach: Approach,
    turn: Option<(f64, f64)>,
    turn_speed: f64,
) -> Route {
    pts.push(end);
    Route {
        name,
        path: Path::spline_through(&pts, DS),
        approach,
        turn,
        turn_speed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_is_consistent() {
        let cfg = Config::default();
        let m = Map::new(&cfg);
        let w = cfg.sim.lane_width;
        let entry = m.ego_path.pose(m.ego_s_entry);
        assert!(
            (entry.x - w / 2.0).abs() < 1e-6 && (entry.y + w).abs() < 0.05,
            "{entry:?}"
        );
        let goal = m.ego_path.pose(m.ego_s_goal);
        assert!((goal.x + w + cfg.sim.goal_distance).abs() < 0.1 && (goal.y - w / 2.0).abs() < 0.02);
        // The left arc has curvature about 1 / (1.5 w).
        let mid = m.ego_path.pose(m.ego_s_entry + 1.5 * w * std::f64::consts::FRAC_PI_4);
        assert!((mid.kappa - 1.0 / (1.5 * w)).abs() < 0.02, "kappa {}", mid.kappa);
        // Every route ends where it should.
        let wl = &m.routes[WEST_LEFT];
        let end = wl.path.pose(wl.path.length());
        assert!((end.x + w / 2.0).abs() < 1e-6 && end.y < -50.0);
        let (t0, t1) = wl.turn.unwrap();
        let p0 = wl.path.pose(t0);
        let p1 = wl.path.pose(t1);
        assert!(
            (p0.y - w / 2.0).abs() < 0.05 && (p1.x + w / 2.0).abs() < 0.05,
            "{p0:?} {p1:?}"
        );
        // The westbound left turn crosses the ego's path near the junction centre.
        let (s, d) = m
            .ego_path
            .project(0.0, w / 2.0 - 1.5 * w + (1.5f64 * 1.5 - 1.0).sqrt() * w, 0.0, 200.0);
        assert!(d.abs() < 0.1 && (s - m.ego_s_entry).abs() < 6.0, "{s} {d}");
    }
}
