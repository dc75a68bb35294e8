//! Prioritized experience replay for ubrl: the transition record (the wire format), a proportional
//! prioritized buffer over a sum/min tree, a samples-per-insert rate limiter, and (in the transport
//! modules) the iceoryx2 ingest path and the gRPC service.
//!
//! **Invariant**: `record`, `sumtree`, `buffer` and `ratelimit` do no IO and keep no clocks.

pub mod buffer;
pub mod ratelimit;
pub mod record;
pub mod sumtree;

pub use buffer::{Batch, BufferConfig, BufferError, PrioritizedBuffer};
pub use ratelimit::{RateLimitConfig, RateLimiter};
pub use record::{Reject, Shape, Transition, HEADS_MAX, OBS_MAX};
