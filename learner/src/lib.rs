//! The learner: the training-count estimator N_t(s, a), the UBRL decision and exploration rules, and
//! (in later modules) the ten-head ensemble, training and checkpoints.
//!
//! **Invariant**: `counts` and `ubrl` are pure (no IO, no clocks).

pub mod bench;
pub mod config;
pub mod counts;
pub mod net;
pub mod nstep;
pub mod policy;
pub mod rollout;
pub mod serve;
pub mod stage;
pub mod td;
pub mod telemetry;
pub mod train;
pub mod ubrl;
pub mod weights;
