//! Protocol buffers and gRPC services shared by replay, learner and actors, and the TensorBoard
//! event-file format (`tfevents`), which is protobuf too.
//!
//! **API boundary**: this is the only crate that depends on tonic and prost; the others use them
//! through the re-exports below, so one version is pinned in one place.

pub use prost;
pub use tonic;

pub mod replay {
    tonic::include_proto!("ubrl.replay.v1");
}

pub mod learner {
    tonic::include_proto!("ubrl.learner.v1");
}

/// TensorFlow's `Event` / `Summary` (the scalar part), for TensorBoard event files.
pub mod tensorboard {
    tonic::include_proto!("tensorboard");
}

pub mod rpc;
pub mod tfevents;
pub mod tls;
