//! gRPC clients of the replay service: a connection helper for the learner (the channel and the
//! bearer token come from `proto::rpc`), and a blocking pusher for actors that cannot reach the
//! service's shared memory.

use crate::wire;
use proto::replay::replay_client::ReplayClient;
use proto::replay::PushRequest;
use proto::rpc::{channel, Bearer, Link, MAX_MESSAGE};
use proto::tonic::{self, service::interceptor::InterceptedService, transport::Channel};
use replay_core::record::Transition;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error(transparent)]
    Link(#[from] proto::rpc::RpcError),
    #[error("gRPC call failed: {0}")]
    Rpc(#[from] tonic::Status),
    #[error("cannot start the client runtime: {0}")]
    Runtime(std::io::Error),
}

pub type Client = ReplayClient<InterceptedService<Channel, Bearer>>;

/// Connect to `addr` (`host:port` or `http://host:port`) presenting `token`, without TLS.
pub async fn connect(addr: &str, token: Option<&str>) -> Result<Client, ClientError> {
    connect_with(
        addr,
        &Link {
            token: token.map(str::to_string),
            ..Default::default()
        },
    )
    .await
}

/// Connect to `addr` over `link` (its token, its TLS trust anchor).
pub async fn connect_with(addr: &str, link: &Link) -> Result<Client, ClientError> {
    Ok(
        ReplayClient::with_interceptor(channel(addr, link).await?, link.bearer()?)
            .max_decoding_message_size(MAX_MESSAGE)
            .max_encoding_message_size(MAX_MESSAGE),
    )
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
        let link = Link {
            token: token.map(str::to_string),
            ..Default::default()
        };
        GrpcPusher::connect_with(addr, &link, actor_id)
    }

    /// The pusher over `link` (its token, its TLS trust anchor).
    pub fn connect_with(addr: &str, link: &Link, actor_id: u32) -> Result<GrpcPusher, ClientError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(ClientError::Runtime)?;
        let client = rt.block_on(connect_with(addr, link))?;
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
