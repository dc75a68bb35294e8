//! Protocol buffers and gRPC services shared by replay, learner and actors.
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

pub mod rpc;
