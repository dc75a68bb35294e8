//! `replay serve`'s settings: loaded from TOML (unknown fields refused) and/or flags, validated once.

use super::*;
use crate::ingest::{IngestConfig, ServiceSizing};
use replay_core::buffer::BufferConfig;
use replay_core::ratelimit::RateLimitConfig;
use replay_core::record::Shape;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;

/// Everything `replay serve` needs. Loaded from TOML (unknown fields refused) and/or flags, then
/// validated once.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// gRPC listen address. Loopback unless told otherwise; anything else needs `token`.
    pub grpc_addr: SocketAddr,
    /// Bearer token every gRPC call must carry (`authorization: Bearer <token>`).
    pub token: Option<String>,
    /// TLS certificate chain and key (PEM) for gRPC and metrics; both or neither.
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    /// Accept the token in clear text on a non-loopback address (logs a warning).
    pub insecure: bool,
    /// iceoryx2 service name of the transition stream.
    pub ipc_service: String,
    pub max_publishers: usize,
    /// Shared-memory samples (each up to 64 transitions) the service's queue holds.
    pub subscriber_buffer: usize,
    pub capacity: usize,
    pub alpha: f64,
    pub eps: f64,
    pub samples_per_insert: f64,
    pub min_size_to_sample: u64,
    pub error_buffer: f64,
    /// Largest batch `Sample` serves.
    pub max_sample_batch: usize,
    /// Snapshot file; written every `snapshot_every` inserts and on SIGTERM.
    pub snapshot: Option<PathBuf>,
    pub snapshot_every: u64,
    /// What valid transitions look like (from the scenario config by default).
    pub obs_dim: usize,
    pub n_actions: usize,
    pub n_heads: usize,
    pub seed: u64,
    /// Serve Prometheus metrics at `http://ADDR/metrics` (off when absent; non-loopback needs `token`).
    pub metrics: Option<SocketAddr>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        let sc = sim::Config::default();
        ServeConfig {
            grpc_addr: proto::rpc::DEFAULT_REPLAY_ADDR.parse().unwrap(),
            token: None,
            tls_cert: None,
            tls_key: None,
            insecure: false,
            ipc_service: crate::ingest::DEFAULT_SERVICE.to_string(),
            max_publishers: ServiceSizing::default().max_publishers,
            subscriber_buffer: ServiceSizing::default().subscriber_buffer,
            capacity: 1_000_000,
            alpha: 0.9,
            eps: 1e-6,
            samples_per_insert: 0.0,
            min_size_to_sample: 64,
            error_buffer: 0.0,
            max_sample_batch: 4096,
            snapshot: None,
            snapshot_every: 100_000,
            obs_dim: sc.obs_dim(),
            n_actions: sc.n_actions(),
            n_heads: 10,
            seed: 0,
            metrics: None,
        }
    }
}

impl ServeConfig {
    pub fn validate(&self) -> Result<(), ServiceError> {
        let bad = |m: String| Err(ServiceError::Config(m));
        self.buffer_config()
            .validate()
            .map_err(|e| ServiceError::Config(e.to_string()))?;
        self.rate_config()
            .validate(self.max_sample_batch)
            .map_err(|e| ServiceError::Config(e.to_string()))?;
        if !self.grpc_addr.ip().is_loopback() && self.token.as_deref().is_none_or(str::is_empty) {
            return bad(format!(
                "grpc_addr {} is not loopback: set a token (--token) before exposing the service",
                self.grpc_addr
            ));
        }
        if let Some(m) = self.metrics.filter(|m| !m.ip().is_loopback()) {
            if self.token.as_deref().is_none_or(str::is_empty) {
                return bad(format!(
                    "metrics address {m} is not loopback: set a token (--token) before exposing it"
                ));
            }
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return bad("tls_cert and tls_key (--tls-cert, --tls-key) go together".into());
        }
        proto::tls::check_listen(
            &[("replay gRPC", Some(self.grpc_addr)), ("replay metrics", self.metrics)],
            self.token.is_some(),
            self.tls_cert.is_some(),
            self.insecure,
        )
        .map_err(|e| ServiceError::Config(e.to_string()))?;
        if self.max_publishers < 1 || self.max_publishers > 4096 {
            return bad(format!(
                "max_publishers must be in 1..=4096, got {}",
                self.max_publishers
            ));
        }
        if self.subscriber_buffer < 1 {
            return bad("subscriber_buffer must be at least 1".into());
        }
        if self.obs_dim == 0 || self.obs_dim > replay_core::OBS_MAX {
            return bad(format!(
                "obs_dim must be in 1..={}, got {}",
                replay_core::OBS_MAX,
                self.obs_dim
            ));
        }
        if self.n_actions == 0 || self.n_actions > 256 {
            return bad(format!("n_actions must be in 1..=256, got {}", self.n_actions));
        }
        if self.n_heads == 0 || self.n_heads > replay_core::HEADS_MAX {
            return bad(format!(
                "n_heads must be in 1..={}, got {}",
                replay_core::HEADS_MAX,
                self.n_heads
            ));
        }
        if self.max_sample_batch == 0 {
            return bad("max_sample_batch must be at least 1".into());
        }
        if self.snapshot.is_some() && self.snapshot_every == 0 {
            return bad("snapshot_every must be at least 1".into());
        }
        Ok(())
    }

    pub fn buffer_config(&self) -> BufferConfig {
        BufferConfig {
            capacity: self.capacity,
            alpha: self.alpha,
            eps: self.eps,
        }
    }

    pub fn rate_config(&self) -> RateLimitConfig {
        RateLimitConfig {
            samples_per_insert: self.samples_per_insert,
            min_size: self.min_size_to_sample,
            error_buffer: self.error_buffer,
        }
    }

    pub fn shape(&self) -> Shape {
        Shape {
            obs_dim: self.obs_dim,
            n_actions: self.n_actions,
            n_heads: self.n_heads,
        }
    }

    pub fn sizing(&self) -> ServiceSizing {
        ServiceSizing {
            max_publishers: self.max_publishers,
            subscriber_buffer: self.subscriber_buffer,
        }
    }

    pub fn ingest_config(&self) -> IngestConfig {
        IngestConfig {
            service: self.ipc_service.clone(),
            ..Default::default()
        }
    }
}
