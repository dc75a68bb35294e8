//! The pure core of prioritized replay: the transition record (the wire format), a proportional
//! prioritized buffer over a sum/min tree, a samples-per-insert rate limiter, per-actor sequence
//! accounting and the snapshot format. The single-process learner uses it as a library; the replay
//! service (`replay`) puts IO, clocks and sockets around it.
//!
//! **Invariant**: nothing here does IO or reads a clock; randomness comes from the caller's
//! generator. The dependency graph keeps it so (`tests/tests/tidy.rs` reads `cargo metadata`).

pub mod buffer;
pub mod ratelimit;
pub mod record;
pub mod sequence;
pub mod snapshot;
pub mod sumtree;
pub mod synth;

pub use buffer::{Batch, BufferConfig, BufferError, PrioritizedBuffer};
pub use ratelimit::{RateLimitConfig, RateLimiter};
pub use record::{Reject, Shape, Transition, HEADS_MAX, OBS_MAX};
