//! The replay service around the pure core (`replay_core`): the iceoryx2 ingest path (actor side
//! `ingest`, service side `ipc`), the gRPC service, and the clients (the actors' writer, the
//! learner's sampler), kept beside the server they talk to.
//!
//! **API boundary**: only `ingest` and `ipc` touch iceoryx2; gRPC types come from `proto`.

pub mod client;
pub mod ingest;
pub mod ipc;
pub mod service;
pub mod wire;
pub mod writer;
