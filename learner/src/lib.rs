//! The learner as a process: the distributed learner server (`serve`: the replay link, the weight
//! stream, checkpoints, metrics), the weight-stream wire format and its client (`weights`), and the
//! update benchmark (`bench`). The algorithm itself is the pure `algo` crate.

pub mod bench;
pub mod replay_config;
pub mod serve;
pub mod subscriber;
pub mod weights;
