//! Typed configuration of the scenario, the ego vehicle, the traffic, the planner and the observation.
//!
//! Every struct rejects unknown fields; [`Config::validate`] runs once at load so the rest of the code
//! can trust the numbers. Defaults are the paper's Table III where it gives a value.

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("malformed config: {0}")]
    Parse(#[from] toml::de::Error),
    #[error("invalid config: {0}")]
    Invalid(String),
}

/// A `[lo, hi]` range a per-vehicle parameter is drawn from uniformly.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Range(pub f64, pub f64);

impl Range {
    fn check(&self, name: &str, min: f64, max: f64) -> Result<(), ConfigError> {
        if !(self.0.is_finite() && self.1.is_finite()) || self.0 > self.1 || self.0 < min || self.1 > max {
            return Err(ConfigError::Invalid(format!(
                "{name} must be a finite range [lo, hi] with {min} <= lo <= hi <= {max}, got [{}, {}]",
                self.0, self.1
            )));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub scenario: ScenarioConfig,
    pub sim: SimConfig,
    pub ego: EgoConfig,
    pub traffic: TrafficConfig,
    pub planner: PlannerConfig,
    pub obs: ObsConfig,
}

/// Numbers in the ego slot.
pub const EGO_DIMS: usize = 7;

/// Longest observation the system carries end to end (the ego plus seven vehicle slots of four
/// numbers): the transition record's fixed arrays and the network's input map are this long.
pub const OBS_MAX: usize = 32;

/// Which world episodes come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    /// Open traffic: random, interactive drivers spawned continuously; an episode is a seed.
    #[default]
    Open,
    /// The case library: fixed deterministic cases; an episode is a case index.
    Cases,
}

/// The world and, for `cases`, the library.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioConfig {
    pub kind: WorldKind,
    /// `paper` (built in: the authors' 1,320 cases) or a library file, relative to the config file.
    pub library: String,
    /// Jitter every case vehicle's position (±2 m) and speed (±1 m/s) with this seed: a held-out
    /// library the learner never trained on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub jitter: Option<u64>,
    /// The ego starts at rest this far (m) before the near lane's centre line.
    pub ego_start: f64,
    /// A library file's contents, read by `files::load_scenario` (so a config travels whole to actors and
    /// into stage checkpoints); empty for the built-in library.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cases: Option<crate::cases::CaseLibrary>,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        ScenarioConfig {
            kind: WorldKind::Open,
            library: "paper".into(),
            jitter: None,
            ego_start: 8.2,
            cases: None,
        }
    }
}

impl ScenarioConfig {
    /// The case library this config names (jitter applied), or `None` in open traffic.
    pub fn library(&self) -> Option<crate::cases::CaseLibrary> {
        if self.kind != WorldKind::Cases {
            return None;
        }
        let lib = match &self.cases {
            Some(l) => l.clone(),
            None => crate::cases::CaseLibrary::paper(),
        };
        Some(match self.jitter {
            Some(seed) => lib.jittered(seed, 2.0, 1.0),
            None => lib,
        })
    }
}

/// Episode timing and termination.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Seconds between decisions (10 Hz in the paper).
    pub decision_dt: f64,
    /// Physics sub-steps per decision.
    pub substeps: u32,
    /// Episode time limit in seconds; reaching it counts as stuck.
    pub time_limit: f64,
    /// Below this speed (m/s) the ego counts as stopped: the stopped clock runs.
    pub stuck_speed: f64,
    /// The stopped clock resets only once the ego reaches this speed (m/s); between the two speeds
    /// it holds. Without this hysteresis a policy that alternates braking and pulling away by a few
    /// centimetres per decision never "keeps stopping", and crawls until the time limit.
    pub moving_speed: f64,
    /// Stopped this long (s) ends the episode as stuck.
    pub stuck_time: f64,
    /// Success once the ego is this far (m) along the westbound exit lane past the junction edge.
    pub goal_distance: f64,
    /// Lane width (m); the junction geometry scales with it.
    pub lane_width: f64,
}

/// Ego vehicle: kinematic bicycle, PID speed and Pure Pursuit steering.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EgoConfig {
    pub wheelbase: f64,
    pub length: f64,
    pub width: f64,
    pub max_accel: f64,
    pub max_brake: f64,
    /// Steering angle limit (rad).
    pub max_steer: f64,
    /// Steering rate limit (rad/s).
    pub max_steer_rate: f64,
    /// Start distance (m) of the ego's centre before the main road's southern edge.
    pub start_distance: Range,
    /// Start speed (m/s).
    pub start_speed: Range,
    pub pid_kp: f64,
    pub pid_ki: f64,
    pub pid_kd: f64,
    /// Pure Pursuit lookahead = max(min_lookahead, lookahead_gain * speed).
    pub min_lookahead: f64,
    pub lookahead_gain: f64,
}

/// Surrounding traffic on the east-west main road.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrafficConfig {
    /// Vehicles enter and leave this far (m) east and west of the junction centre.
    pub road_half_length: f64,
    /// Time gap (s) between consecutive vehicles entering one approach.
    pub spawn_headway: Range,
    /// IDM desired speed (m/s).
    pub desired_speed: Range,
    /// IDM safe time headway (s).
    pub time_headway: Range,
    /// IDM minimum standstill gap (m).
    pub min_gap: Range,
    /// IDM maximum acceleration (m/s^2).
    pub accel: Range,
    /// IDM comfortable deceleration (m/s^2).
    pub comfort_brake: Range,
    /// Physical braking limit (m/s^2) that caps the IDM deceleration.
    pub max_brake: f64,
    /// Each vehicle's probability of ignoring the ego is drawn from this range; the vehicle then
    /// decides once, at spawn, whether it ignores the ego for its whole life.
    pub ignore_ego_prob: Range,
    /// Probability that an eastbound vehicle (from the ego's left) turns right into the stem.
    pub turn_prob_eastbound: f64,
    /// Probability that a westbound vehicle (from the ego's right) turns left into the stem.
    pub turn_prob_westbound: f64,
    /// Lateral acceleration (m/s^2) that sets the speed through a turn.
    pub turn_lat_accel: f64,
    pub vehicle_length: Range,
    pub vehicle_width: f64,
    /// Forward corridor length (s of travel at the current speed, at least `min_lookahead` m).
    pub lookahead_time: f64,
    pub min_lookahead: f64,
}

/// The Frenet lattice planner (paper Table III).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Number of sampled end speeds per lateral offset (the paper's n = 7).
    pub n: usize,
    /// Lateral end offsets (m) sampled; each must lie within +-max_width.
    pub lateral_offsets: Vec<f64>,
    pub max_width: f64,
    pub min_speed_kmh: f64,
    pub max_speed_kmh: f64,
    /// Candidate horizon (s).
    pub t_end: f64,
    /// Time between trajectory samples (s).
    pub sample_dt: f64,
    pub k_j: f64,
    pub k_t: f64,
    pub k_p: f64,
    /// Safety margin (m) added around every box in the planner's collision check.
    pub collision_margin: f64,
    /// Re-initialise from the measured state when it drifts this far (m or m/s) from the plan.
    pub replan_tolerance: f64,
}

/// Observation layout: the ego plus `left_slots` vehicles from the left and `right_slots` from the right.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObsConfig {
    pub left_slots: usize,
    pub right_slots: usize,
    /// Normalisation bounds: x, y in metres, velocities in m/s.
    pub x_range: Range,
    pub y_range: Range,
    pub v_range: Range,
    /// Add each vehicle's longitudinal acceleration to its slot (not in the paper's state, which has
    /// location, velocity and heading): a vehicle slowing to yield or to turn looks, in one frame
    /// without it, like one that will not. Off by default.
    pub vehicle_accel: bool,
    /// Normalisation bounds of that acceleration (m/s²).
    pub a_range: Range,
}

impl ObsConfig {
    /// Numbers per vehicle slot: x, y, vx, vy, and the acceleration when enabled.
    pub fn slot_dims(&self) -> usize {
        4 + self.vehicle_accel as usize
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            decision_dt: 0.1,
            substeps: 2,
            time_limit: 40.0,
            stuck_speed: 0.1,
            moving_speed: 1.0,
            stuck_time: 5.0,
            goal_distance: 20.0,
            lane_width: 3.5,
        }
    }
}

impl Default for EgoConfig {
    fn default() -> Self {
        EgoConfig {
            wheelbase: 2.8,
            length: 4.6,
            width: 1.9,
            max_accel: 3.0,
            max_brake: 6.0,
            max_steer: 0.6,
            max_steer_rate: 1.2,
            start_distance: Range(12.0, 25.0),
            start_speed: Range(3.0, 6.0),
            pid_kp: 1.5,
            pid_ki: 0.2,
            pid_kd: 0.0,
            min_lookahead: 3.0,
            lookahead_gain: 0.4,
        }
    }
}

impl Default for TrafficConfig {
    fn default() -> Self {
        TrafficConfig {
            road_half_length: 90.0,
            spawn_headway: Range(1.5, 5.0),
            desired_speed: Range(7.0, 11.0),
            time_headway: Range(1.0, 2.0),
            min_gap: Range(2.0, 4.0),
            accel: Range(1.0, 2.5),
            comfort_brake: Range(1.5, 3.0),
            max_brake: 7.0,
            ignore_ego_prob: Range(0.0, 0.6),
            turn_prob_eastbound: 0.2,
            turn_prob_westbound: 0.25,
            turn_lat_accel: 2.5,
            vehicle_length: Range(4.2, 5.0),
            vehicle_width: 1.9,
            lookahead_time: 4.0,
            min_lookahead: 25.0,
        }
    }
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            n: 7,
            lateral_offsets: vec![0.0],
            max_width: 2.0,
            min_speed_kmh: 0.0,
            max_speed_kmh: 30.0,
            t_end: 6.0,
            sample_dt: 0.1,
            k_j: 0.1,
            k_t: 0.1,
            k_p: 1.0,
            collision_margin: 0.3,
            replan_tolerance: 1.0,
        }
    }
}

impl Default for ObsConfig {
    fn default() -> Self {
        ObsConfig {
            left_slots: 1,
            right_slots: 2,
            x_range: Range(-90.0, 90.0),
            y_range: Range(-60.0, 30.0),
            v_range: Range(-15.0, 15.0),
            vehicle_accel: false,
            a_range: Range(-7.0, 3.0),
        }
    }
}

/// `v` finite and within its physical range `[lo, hi]` (a value outside it would make an episode
/// meaningless or never end).
fn within(name: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::Invalid(format!(
            "{name} must lie in [{lo}, {hi}], got {v}"
        )))
    }
}

/// A count within `[lo, hi]`.
fn count(name: &str, v: usize, lo: usize, hi: usize) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::Invalid(format!(
            "{name} must lie in [{lo}, {hi}], got {v}"
        )))
    }
}

impl Config {
    /// Parse TOML text and validate it.
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parse TOML text whose case library (if it names a file) `read_library` supplies: given the
    /// library's name as written, it returns the file's text or why it cannot. The file IO lives
    /// with the caller (`files::load_scenario`), so the simulator does none.
    pub fn from_toml_with_library(
        text: &str,
        read_library: impl FnOnce(&str) -> Result<String, String>,
    ) -> Result<Config, ConfigError> {
        let mut cfg: Config = toml::from_str(text)?;
        let sc = &mut cfg.scenario;
        if sc.kind == WorldKind::Cases && sc.library != "paper" && sc.cases.is_none() {
            let name = sc.library.clone();
            let bad = |e: String| ConfigError::Invalid(format!("case library {name}: {e}"));
            let lib = crate::cases::CaseLibrary::from_toml(&read_library(&name).map_err(bad)?)
                .map_err(|e| bad(e.to_string()))?;
            sc.cases = Some(lib);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Number of discrete actions: every lattice candidate plus the brake trajectory.
    pub fn n_actions(&self) -> usize {
        self.planner.n * self.planner.lateral_offsets.len() + 1
    }

    /// Length of the observation vector.
    pub fn obs_dim(&self) -> usize {
        EGO_DIMS + self.obs.slot_dims() * (self.obs.left_slots + self.obs.right_slots)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        // Traffic first: the goal and the case library are checked against its road length.
        self.validate_traffic()?;
        self.validate_scenario()?;
        self.validate_sim()?;
        self.validate_ego()?;
        self.validate_planner()?;
        self.validate_obs()
    }

    fn validate_sim(&self) -> Result<(), ConfigError> {
        let s = &self.sim;
        within("sim.decision_dt", s.decision_dt, 0.01, 2.0)?;
        count("sim.substeps", s.substeps as usize, 1, 100)?;
        within("sim.time_limit", s.time_limit, 1.0, 600.0)?;
        within("sim.stuck_time", s.stuck_time, 0.1, 600.0)?;
        within("sim.stuck_speed", s.stuck_speed, 0.001, 5.0)?;
        within("sim.moving_speed", s.moving_speed, 0.001, 10.0)?;
        if s.moving_speed < s.stuck_speed {
            return Err(ConfigError::Invalid(format!(
                "sim.moving_speed must be at least sim.stuck_speed ({}), got {}",
                s.stuck_speed, s.moving_speed
            )));
        }
        within("sim.lane_width", s.lane_width, 2.0, 6.0)?;
        // The goal lies on the exit lane, which is road_half_length − lane_width long.
        let exit = self.traffic.road_half_length - s.lane_width - 5.0;
        within("sim.goal_distance", s.goal_distance, 1.0, exit.max(1.0))
    }

    fn validate_ego(&self) -> Result<(), ConfigError> {
        let e = &self.ego;
        within("ego.wheelbase", e.wheelbase, 1.0, 6.0)?;
        within("ego.length", e.length, 2.0, 12.0)?;
        within("ego.width", e.width, 1.0, 3.5)?;
        within("ego.max_accel", e.max_accel, 0.1, 10.0)?;
        within("ego.max_brake", e.max_brake, 0.1, 12.0)?;
        within("ego.max_steer", e.max_steer, 0.05, 1.2)?;
        within("ego.max_steer_rate", e.max_steer_rate, 0.05, 10.0)?;
        within("ego.min_lookahead", e.min_lookahead, 0.5, 30.0)?;
        if e.wheelbase >= e.length {
            return Err(ConfigError::Invalid(
                "ego.wheelbase must be shorter than ego.length".into(),
            ));
        }
        e.start_distance.check("ego.start_distance", 0.0, 80.0)?;
        e.start_speed.check("ego.start_speed", 0.0, 15.0)?;
        within("ego.pid_kp", e.pid_kp, 0.0, 20.0)?;
        within("ego.pid_ki", e.pid_ki, 0.0, 20.0)?;
        within("ego.pid_kd", e.pid_kd, 0.0, 20.0)?;
        within("ego.lookahead_gain", e.lookahead_gain, 0.0, 5.0)
    }

    fn validate_traffic(&self) -> Result<(), ConfigError> {
        let t = &self.traffic;
        within("traffic.road_half_length", t.road_half_length, 30.0, 2000.0)?;
        t.spawn_headway.check("traffic.spawn_headway", 0.5, 1e6)?;
        t.desired_speed.check("traffic.desired_speed", 0.5, 40.0)?;
        t.time_headway.check("traffic.time_headway", 0.1, 10.0)?;
        t.min_gap.check("traffic.min_gap", 0.0, 20.0)?;
        t.accel.check("traffic.accel", 0.1, 10.0)?;
        t.comfort_brake.check("traffic.comfort_brake", 0.1, 10.0)?;
        t.ignore_ego_prob.check("traffic.ignore_ego_prob", 0.0, 1.0)?;
        t.vehicle_length.check("traffic.vehicle_length", 2.0, 20.0)?;
        within("traffic.max_brake", t.max_brake, 0.1, 15.0)?;
        within("traffic.vehicle_width", t.vehicle_width, 1.0, 3.5)?;
        within("traffic.turn_lat_accel", t.turn_lat_accel, 0.1, 10.0)?;
        within("traffic.lookahead_time", t.lookahead_time, 0.1, 20.0)?;
        within("traffic.min_lookahead", t.min_lookahead, 1.0, 200.0)?;
        within("traffic.turn_prob_eastbound", t.turn_prob_eastbound, 0.0, 1.0)?;
        within("traffic.turn_prob_westbound", t.turn_prob_westbound, 0.0, 1.0)
    }

    fn validate_planner(&self) -> Result<(), ConfigError> {
        let p = &self.planner;
        count("planner.n", p.n, 1, 32)?;
        count("planner.lateral_offsets (entries)", p.lateral_offsets.len(), 1, 8)?;
        within("planner.max_width", p.max_width, 0.0, 5.0)?;
        for &d in &p.lateral_offsets {
            if !(d.is_finite() && d.abs() <= p.max_width) {
                return Err(ConfigError::Invalid(format!(
                    "planner.lateral_offsets entry {d} lies outside +-max_width ({})",
                    p.max_width
                )));
            }
        }
        within("planner.min_speed_kmh", p.min_speed_kmh, 0.0, 150.0)?;
        within("planner.max_speed_kmh", p.max_speed_kmh, 0.0, 150.0)?;
        if p.min_speed_kmh > p.max_speed_kmh {
            return Err(ConfigError::Invalid(format!(
                "planner.min_speed_kmh ({}) exceeds planner.max_speed_kmh ({})",
                p.min_speed_kmh, p.max_speed_kmh
            )));
        }
        if p.n > 1 && p.min_speed_kmh == p.max_speed_kmh {
            return Err(ConfigError::Invalid(
                "planner.n > 1 needs min_speed_kmh < max_speed_kmh, or the candidates coincide".into(),
            ));
        }
        within("planner.t_end", p.t_end, 0.5, 20.0)?;
        within("planner.sample_dt", p.sample_dt, 0.01, 1.0)?;
        if p.sample_dt > p.t_end {
            return Err(ConfigError::Invalid(
                "planner.sample_dt must not exceed planner.t_end".into(),
            ));
        }
        within("planner.k_j", p.k_j, 1e-6, 1e6)?;
        within("planner.k_t", p.k_t, 1e-6, 1e6)?;
        within("planner.k_p", p.k_p, 1e-6, 1e6)?;
        within("planner.collision_margin", p.collision_margin, 0.0, 5.0)?;
        within("planner.replan_tolerance", p.replan_tolerance, 0.01, 100.0)
    }

    fn validate_obs(&self) -> Result<(), ConfigError> {
        let o = &self.obs;
        for (n, r) in [
            ("obs.x_range", o.x_range),
            ("obs.y_range", o.y_range),
            ("obs.v_range", o.v_range),
            ("obs.a_range", o.a_range),
        ] {
            if !(r.0.is_finite() && r.1.is_finite() && r.0 < r.1 && r.0 >= -1e4 && r.1 <= 1e4) {
                return Err(ConfigError::Invalid(format!(
                    "{n} must satisfy -10000 <= lo < hi <= 10000, got [{}, {}]",
                    r.0, r.1
                )));
            }
        }
        if self.obs_dim() > OBS_MAX {
            return Err(ConfigError::Invalid(format!(
                "obs slots ({} left + {} right) make {} numbers; at most {} fit a transition",
                o.left_slots,
                o.right_slots,
                self.obs_dim(),
                OBS_MAX
            )));
        }
        Ok(())
    }
}

impl Config {
    fn validate_scenario(&self) -> Result<(), ConfigError> {
        let sc = &self.scenario;
        if !(sc.ego_start.is_finite() && (2.0..=60.0).contains(&sc.ego_start)) {
            return Err(ConfigError::Invalid(format!(
                "scenario.ego_start must lie in [2, 60] m, got {}",
                sc.ego_start
            )));
        }
        if sc.kind != WorldKind::Cases {
            return Ok(());
        }
        if sc.library != "paper" && sc.cases.is_none() {
            return Err(ConfigError::Invalid(format!(
                "scenario.library {:?} is a file: load the config from its file so the library is read",
                sc.library
            )));
        }
        let reach = self.traffic.road_half_length - 10.0;
        let lib = sc.library().expect("kind is cases");
        lib.validate(reach)
            .map_err(|e| ConfigError::Invalid(format!("case library {:?}: {e}", sc.library)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_match_the_paper() {
        let c = Config::default();
        c.validate().unwrap();
        assert_eq!(c.planner.n, 7);
        assert_eq!(c.n_actions(), 8);
        assert_eq!(c.obs_dim(), 19);
        assert_eq!(c.planner.max_width, 2.0);
        assert_eq!(c.planner.t_end, 6.0);
    }

    #[test]
    fn empty_toml_gives_defaults() {
        assert_eq!(Config::from_toml("").unwrap(), Config::default());
    }

    fn err(text: &str) -> String {
        Config::from_toml(text).unwrap_err().to_string()
    }

    #[test]
    fn bad_configs_are_refused_clearly() {
        assert!(err("[planner]\nn = 0").contains("planner.n must lie in [1, 32], got 0"));
        assert!(err("[planner]\nt_end = -1.0").contains("planner.t_end must lie in [0.5, 20], got -1"));
        assert!(err("[planner]\nmin_speed_kmh = 40.0").contains("exceeds planner.max_speed_kmh"));
        let e = err("[planner]\nwobble = 3");
        assert!(e.contains("unknown field") && e.contains("wobble"), "{e}");
        assert!(err("[sim]\nsubsteps = 0").contains("substeps"));
        assert!(err("[sim]\nmoving_speed = 0.05").contains("sim.moving_speed must be at least sim.stuck_speed"));
        assert!(err("[traffic]\nspawn_headway = [5.0, 1.0]").contains("traffic.spawn_headway"));
        assert!(err("[planner]\nlateral_offsets = [3.0]").contains("outside +-max_width"));
        assert!(err("colour = 1").contains("unknown field"));
        assert!(err("[sim\n").starts_with("malformed config"));
    }

    #[test]
    fn a_case_library_file_is_read_relative_to_the_config_and_checked() {
        let lib = "[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 20.0\n\n[[case]]\n[[case.vehicle]]\nside = \"right\"\noffset = 5.0\nspeed = 3.0\n";
        let text = "[scenario]\nkind = \"cases\"\nlibrary = \"two.toml\"\n";
        let with = |l: &str| {
            let l = l.to_string();
            Config::from_toml_with_library(text, move |name| {
                assert_eq!(name, "two.toml");
                Ok(l)
            })
        };
        let c = with(lib).unwrap();
        assert_eq!(c.scenario.library().unwrap().cases.len(), 2);
        // The config travels whole (to actors and into checkpoints): its library comes along.
        let back: Config = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        back.validate().unwrap();
        // A vehicle off the road is refused, naming the case.
        let e = with(&lib.replace("offset = 5.0", "offset = 500.0"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("case 1: vehicle 0 is off the road"), "{e}");
        let e = with("").unwrap_err().to_string();
        assert!(e.contains("case library is empty"), "{e}");
        let e = Config::from_toml_with_library(text, |_| Err("no such file".into()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("case library two.toml: no such file"), "{e}");
        // Without a file to read it from, a library path is refused.
        let e = err("[scenario]\nkind = \"cases\"\nlibrary = \"two.toml\"");
        assert!(e.contains("load the config from its file"), "{e}");
        assert!(err("[scenario]\nkind = \"maze\"").contains("unknown variant"));
        assert!(err("[scenario]\nego_start = 1e6").contains("scenario.ego_start"));
    }

    /// Every scalar setting outside its physical range is refused, naming the field and the range
    /// (values just outside both ends, NaN and infinities).
    #[test]
    fn every_number_outside_its_range_is_refused_by_name() {
        let fields: &[(&str, &str, f64, f64)] = &[
            ("sim", "decision_dt", 0.01, 2.0),
            ("sim", "time_limit", 1.0, 600.0),
            ("sim", "stuck_time", 0.1, 600.0),
            ("sim", "stuck_speed", 0.001, 5.0),
            ("sim", "lane_width", 2.0, 6.0),
            ("sim", "goal_distance", 1.0, 81.5),
            ("ego", "wheelbase", 1.0, 6.0),
            ("ego", "length", 2.0, 12.0),
            ("ego", "width", 1.0, 3.5),
            ("ego", "max_accel", 0.1, 10.0),
            ("ego", "max_brake", 0.1, 12.0),
            ("ego", "max_steer", 0.05, 1.2),
            ("ego", "max_steer_rate", 0.05, 10.0),
            ("ego", "min_lookahead", 0.5, 30.0),
            ("ego", "pid_kp", 0.0, 20.0),
            ("ego", "pid_ki", 0.0, 20.0),
            ("ego", "pid_kd", 0.0, 20.0),
            ("ego", "lookahead_gain", 0.0, 5.0),
            ("traffic", "road_half_length", 30.0, 2000.0),
            ("traffic", "max_brake", 0.1, 15.0),
            ("traffic", "vehicle_width", 1.0, 3.5),
            ("traffic", "turn_lat_accel", 0.1, 10.0),
            ("traffic", "lookahead_time", 0.1, 20.0),
            ("traffic", "min_lookahead", 1.0, 200.0),
            ("traffic", "turn_prob_eastbound", 0.0, 1.0),
            ("traffic", "turn_prob_westbound", 0.0, 1.0),
            ("planner", "max_width", 0.0, 5.0),
            ("planner", "t_end", 0.5, 20.0),
            ("planner", "sample_dt", 0.01, 1.0),
            ("planner", "k_j", 1e-6, 1e6),
            ("planner", "k_t", 1e-6, 1e6),
            ("planner", "k_p", 1e-6, 1e6),
            ("planner", "collision_margin", 0.0, 5.0),
            ("planner", "replan_tolerance", 0.01, 100.0),
        ];
        for &(section, field, lo, hi) in fields {
            let want = format!("{section}.{field} must lie in [{lo}, {hi}]");
            let below = if lo > 0.0 { lo * 0.5 } else { -1.0 };
            for v in [below, hi * 2.0 + 1.0] {
                let e = err(&format!("[{section}]\n{field} = {v:?}"));
                assert!(e.contains(&want), "{section}.{field} = {v}: {e}");
            }
            for v in ["nan", "inf", "-inf"] {
                let e = err(&format!("[{section}]\n{field} = {v}"));
                assert!(e.contains(&want), "{section}.{field} = {v}: {e}");
            }
            // Both ends are accepted on their own (other checks aside).
            for v in [lo, hi] {
                let text = format!("[{section}]\n{field} = {v:?}");
                if let Err(e) = Config::from_toml(&text) {
                    assert!(
                        !e.to_string().contains(&want),
                        "{section}.{field} = {v} is in range: {e}"
                    );
                }
            }
        }
        // The values that used to hang an evaluation.
        assert!(err("[sim]\nlane_width = 1e6").contains("sim.lane_width must lie in [2, 6]"));
        assert!(err("[sim]\ndecision_dt = 1e-9").contains("sim.decision_dt must lie in [0.01, 2]"));
        assert!(err("[sim]\nsubsteps = 100000").contains("sim.substeps must lie in [1, 100]"));
    }
}
