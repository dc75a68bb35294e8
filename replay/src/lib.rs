//! Prioritized experience replay for ubrl: the transition record (the wire format), a proportional
//! prioritized buffer over a sum/min tree, a samples-per-insert rate limiter, the iceoryx2 ingest
//! path (actor side `ingest`, service side `ipc`), and the gRPC service and clients.
//!
//! **Invariant**: `record`, `sumtree`, `buffer`, `sequence`, `snapshot` and `ratelimit` do no IO and keep no clocks.
//! **API boundary**: only `ingest` and `ipc` touch iceoryx2; gRPC types come from `proto`.

pub mod buffer;
pub mod client;
pub mod ingest;
pub mod ipc;
pub mod metrics;
pub mod ratelimit;
pub mod record;
pub mod sequence;
pub mod service;
pub mod snapshot;
pub mod sumtree;
pub mod synth;
pub mod wire;

pub use buffer::{Batch, BufferConfig, BufferError, PrioritizedBuffer};
pub use ratelimit::{RateLimitConfig, RateLimiter};
pub use record::{Reject, Shape, Transition, HEADS_MAX, OBS_MAX};
