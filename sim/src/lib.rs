//! The T-junction world: simulator, Frenet lattice planner, controllers, observations and the
//! rule-based driving policies that every learned policy is measured against.
//!
//! **Invariant**: nothing in this crate does IO. An episode is a pure function of (config, seed,
//! actions).

pub mod cases;
pub mod config;
pub mod control;
pub mod episode;
pub mod geom;
pub mod map;
pub mod obs;
pub mod path;
pub mod planner;
pub mod poly;
pub mod traj;
pub mod world;

pub use cases::{Case, CaseLibrary, Side};
pub use config::OBS_MAX;
pub use config::{Config, ConfigError, WorldKind};
pub use episode::{
    digest, episode_seed, run_episode, Baseline, BatchPolicy, Episode, EpisodeError, EpisodeSummary, GapRule, Oracle,
    Outcome, Policy, Scenario, Source, StepInfo,
};
