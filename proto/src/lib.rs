//! Protocol buffers and gRPC services shared by replay, learner and actors, the links between them
//! (token, TLS) and their command-line settings.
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

pub mod args;
pub mod rpc;
pub mod tls;
