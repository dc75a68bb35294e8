//! The UBRL algorithm in one crate a researcher can read top to bottom, free of servers: the
//! ten-head ensemble (`net`), its TD targets, loss and priorities (`td`), the training-count
//! estimator N_t(s, a) (`counts`), n-step assembly (`nstep`), acting with exploration (`rollout`),
//! reading Q tables (`qtable`), the UBRL and exploration rules (`ubrl`), the policies eval and Python drive (`policy`), the run
//! config (`config`), the stage format (`stage`), the learner's curves (`curves`) and
//! single-process training, paper Alg. 1 (`train`).
//!
//! **Invariant**: no tokio, tonic, iceoryx2, clap or indicatif in this crate's dependency tree;
//! `tests/tests/tidy.rs` checks it from `cargo metadata`. The only IO is reading and writing stage
//! files and curves, always through `files::write_atomic` and `tfevents`.

pub mod config;
pub mod counts;
pub mod curves;
pub mod net;
pub mod nstep;
pub mod policy;
pub mod qtable;
pub mod rollout;
pub mod stage;
pub mod td;
pub mod train;
pub mod ubrl;
