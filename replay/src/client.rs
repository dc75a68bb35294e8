//! gRPC clients of the replay service: a connection helper with bearer-token auth for the learner,
//! and a blocking pusher for actors that cannot reach the service's shared memory.

use crate::record::Transition;
use crate::service::MAX_MESSAGE;
use crate::wire;
use proto::replay::replay_client::ReplayClient;
use proto::replay::PushRequest;
use proto::tonic::{self, metadata::MetadataValue, service::interceptor::InterceptedService, transport::Channel};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("invalid replay address {addr:?}: {reason}")]
    Address { addr: String, reason: String },
    #[error("cannot connect to {addr}: {reason}")]
    Connect { addr: String, reason: String },
    #[error("token is not valid header text")]
    Token,
    #[error("gRPC call failed: {0}")]
    Rpc(#[from] tonic::Status),
    #[error("cannot start the client runtime: {0}")]
    Runtime(std::io::Error),
}

/// Adds `authorization: Bearer <token>` to every request when a token is set.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl Bearer {
    /// The interceptor for `token` (none: calls go out without the header).
    pub fn new(token: Option<&str>) -> Result<Bearer, ClientError> {
        Ok(Bearer(match token {
            Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| ClientError::Token)?),
            None => None,
        }))
    }
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

pub type Client = ReplayClient<InterceptedService<Channel, Bearer>>;

/// Connect to `addr` (`host:port` or `http://host:port`).
pub async fn connect(addr: &str, token: Option<&str>) -> Result<Client, ClientError> {
    Ok(
        ReplayClient::with_interceptor(channel(addr).await?, Bearer::new(token)?)
            .max_decoding_message_size(MAX_MESSAGE)
            .max_encoding_message_size(MAX_MESSAGE),
    )
}

/// A gRPC channel to `addr` (`host:port` or `http://host:port`) with Nagle off and a 5 s connect
/// timeout; the learner's clients use it too.
pub async fn channel(addr: &str) -> Result<Channel, ClientError> {
    let uri = if addr.starts_with("http://") || addr.starts_with("https://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    };
    let endpoint = Channel::from_shared(uri).map_err(|e| ClientError::Address {
        addr: addr.to_string(),
        reason: e.to_string(),
    })?;
    endpoint
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .connect()
        .await
        .map_err(|e| ClientError::Connect {
            addr: addr.to_string(),
            reason: format!(
                "{e} ({})",
                std::error::Error::source(&e).map(|s| s.to_string()).unwrap_or_default()
            ),
        })
}

/// Blocking pusher over the client-streaming `Push` RPC, for actors on other machines. Like the
/// shared-memory publisher it stamps actor id and sequence numbers and reports delivery: `Ok` means
/// the service has accepted or explicitly rejected every transition of the batch.
pub struct GrpcPusher {
    rt: tokio::runtime::Runtime,
    client: Client,
    actor_id: u32,
    incarnation: u32,
    next_seq: u64,
}

impl GrpcPusher {
    pub fn connect(addr: &str, token: Option<&str>, actor_id: u32) -> Result<GrpcPusher, ClientError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(ClientError::Runtime)?;
        let client = rt.block_on(connect(addr, token))?;
        Ok(GrpcPusher {
            rt,
            client,
            actor_id,
            incarnation: crate::ingest::new_incarnation(),
            next_seq: 0,
        })
    }

    /// Send a batch; returns (accepted, rejected).
    pub fn push_batch(&mut self, ts: &[Transition]) -> Result<(u64, u64), ClientError> {
        let mut stamped: Vec<Transition> = ts.to_vec();
        for (i, t) in stamped.iter_mut().enumerate() {
            t.actor_id = self.actor_id;
            t.incarnation = self.incarnation;
            t.seq = self.next_seq + i as u64;
        }
        let msgs: Vec<PushRequest> = stamped
            .chunks(1024)
            .map(|c| PushRequest {
                batch: Some(wire::to_columns(c)),
            })
            .collect();
        let reply = self
            .rt
            .block_on(self.client.push(tokio_stream::iter(msgs)))?
            .into_inner();
        self.next_seq += ts.len() as u64;
        Ok((reply.accepted, reply.rejected))
    }
}
