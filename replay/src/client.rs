//! gRPC clients of the replay service: a connection helper for the learner (the channel and the
//! bearer token come from `proto::rpc`), and a blocking pusher for actors that cannot reach the
//! service's shared memory.

use crate::wire;
use proto::replay::replay_client::ReplayClient;
use proto::replay::{PushReply, PushRequest, StatsRequest};
use proto::rpc::{channel, Bearer, Link, MAX_MESSAGE};
use proto::tonic::{self, service::interceptor::InterceptedService, transport::Channel};
use replay_core::record::Transition;
use std::collections::VecDeque;
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error(transparent)]
    Link(#[from] proto::rpc::RpcError),
    #[error("gRPC call failed: {0}")]
    Rpc(#[from] tonic::Status),
    #[error("cannot start the client runtime: {0}")]
    Runtime(std::io::Error),
    #[error("no answer to a push within {0:?}")]
    Deadline(Duration),
    #[error("the replay service asked for older records {0} times in a row")]
    ResendLoop(usize),
}

/// The longest a `Push` may take before the pusher calls it failed. The service answers within
/// about 2 s even when its rate limiter holds inserts back, so a call this old is a stalled
/// connection; without a deadline an actor waited on one forever after the learner had finished.
pub const PUSH_DEADLINE: Duration = Duration::from_secs(15);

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
/// the service has accepted or explicitly rejected every transition of the batch. It keeps its
/// identity (actor, incarnation, next number) across reconnects, and copies of what the service
/// has not yet made durable: a service restored from an older snapshot asks for them again
/// (`PushReply.resend_from`) instead of counting them lost.
pub struct GrpcPusher {
    rt: tokio::runtime::Runtime,
    client: Client,
    addr: String,
    link: Link,
    actor_id: u32,
    incarnation: u32,
    next_seq: u64,
    deadline: Duration,
    /// Copies of the records from the service's durable mark to `next_seq`, oldest first.
    retained: VecDeque<Transition>,
    /// Transitions sent again because a restored service asked for them.
    pub resent: u64,
    /// Transitions dropped from the copies because they were full (see [`crate::ingest::MAX_RETAINED`]).
    pub unretained: u64,
}

/// Pushes answered "resend" in a row before the pusher calls the service broken.
const MAX_RESEND_ROUNDS: usize = 3;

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
            addr: addr.to_string(),
            link: link.clone(),
            actor_id,
            incarnation: crate::ingest::new_incarnation(),
            next_seq: 0,
            deadline: PUSH_DEADLINE,
            retained: VecDeque::new(),
            resent: 0,
            unretained: 0,
        })
    }

    /// A new connection, same stream: what the old one delivered stays delivered.
    pub fn reconnect(&mut self) -> Result<(), ClientError> {
        self.client = self.rt.block_on(connect_with(&self.addr, &self.link))?;
        Ok(())
    }

    /// This start's stream id (a restarted actor is a new stream).
    pub fn incarnation(&self) -> u32 {
        self.incarnation
    }

    /// Sequence number the next transition will carry (= transitions delivered so far).
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Transitions the service has inserted (its `Stats`), within the push deadline.
    pub fn inserted(&mut self) -> Result<u64, ClientError> {
        let (client, deadline) = (&mut self.client, self.deadline);
        let call = async move { tokio::time::timeout(deadline, client.stats(StatsRequest {})).await };
        let reply = self.rt.block_on(call).map_err(|_| ClientError::Deadline(deadline))??;
        Ok(reply.into_inner().inserted)
    }

    /// A shorter (or longer) deadline per push (tests).
    pub fn with_deadline(self, deadline: Duration) -> GrpcPusher {
        GrpcPusher { deadline, ..self }
    }

    /// Send a batch; returns (accepted, rejected). A service that asks for older records first
    /// gets the copies this pusher kept, then the batch.
    pub fn push_batch(&mut self, ts: &[Transition]) -> Result<(u64, u64), ClientError> {
        let mut stamped: Vec<Transition> = ts.to_vec();
        for (i, t) in stamped.iter_mut().enumerate() {
            t.actor_id = self.actor_id;
            t.incarnation = self.incarnation;
            t.seq = self.next_seq + i as u64;
        }
        let (mut accepted, mut rejected, mut from) = (0, 0, None);
        for _ in 0..MAX_RESEND_ROUNDS {
            let (send, accept_gap) = match from {
                None => (stamped.clone(), false),
                Some(f) => self.resend_from(f, &stamped),
            };
            let reply = self.call(&send, accept_gap)?;
            (accepted, rejected) = (accepted + reply.accepted, rejected + reply.rejected);
            if let Some(f) = reply.resend_from {
                tracing::warn!(
                    actor = self.actor_id,
                    from = f,
                    "the replay service restarted from an older snapshot: sending what it lacks again"
                );
                from = Some(f);
                continue;
            }
            self.resent += (send.len() - stamped.len()) as u64;
            self.next_seq += ts.len() as u64;
            self.retain(&stamped, reply.durable_seq);
            return Ok((accepted, rejected));
        }
        Err(ClientError::ResendLoop(MAX_RESEND_ROUNDS))
    }

    /// The kept copies from `f` on, then `batch`; `true` when copies from `f` are no longer held
    /// (the service then counts the missing numbers as lost).
    fn resend_from(&self, f: u64, batch: &[Transition]) -> (Vec<Transition>, bool) {
        let mut send: Vec<Transition> = self.retained.iter().filter(|t| t.seq >= f).copied().collect();
        let first = send.first().map_or(self.next_seq, |t| t.seq);
        send.extend_from_slice(batch);
        (send, first > f)
    }

    fn call(&mut self, ts: &[Transition], accept_gap: bool) -> Result<PushReply, ClientError> {
        let msgs: Vec<PushRequest> = ts
            .chunks(1024)
            .map(|c| PushRequest {
                batch: Some(wire::to_columns(c)),
                accept_gap,
            })
            .collect();
        let (client, deadline) = (&mut self.client, self.deadline);
        let call = async move { tokio::time::timeout(deadline, client.push(tokio_stream::iter(msgs))).await };
        let reply = self.rt.block_on(call).map_err(|_| ClientError::Deadline(deadline))??;
        Ok(reply.into_inner())
    }

    /// Keep copies of `ts` until the service says they are durable; drop those it now holds.
    fn retain(&mut self, ts: &[Transition], durable: u64) {
        while self.retained.front().is_some_and(|t| t.seq < durable) {
            self.retained.pop_front();
        }
        // `ts` is numbered consecutively: what it holds below `durable` is durable already.
        let fresh = &ts[ts.iter().take_while(|t| t.seq < durable).count()..];
        crate::ingest::keep_copies(&mut self.retained, fresh, &mut self.unretained, self.actor_id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    /// A server that accepts and then never answers: the push fails at its deadline instead of
    /// waiting forever (what kept an actor alive after its run had ended).
    #[test]
    fn a_push_nobody_answers_fails_at_its_deadline() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        std::thread::spawn(move || {
            let mut held = Vec::new();
            for c in listener.incoming().flatten() {
                let mut c2 = c.try_clone().unwrap();
                // Read (and drop) whatever the client sends, so its writes never block.
                std::thread::spawn(move || while c2.read(&mut [0u8; 4096]).is_ok_and(|n| n > 0) {});
                held.push(c);
            }
        });
        let mut p = GrpcPusher::connect(&addr, None, 1)
            .unwrap()
            .with_deadline(Duration::from_millis(300));
        let t0 = std::time::Instant::now();
        let e = p.push_batch(&[replay_core::synth::transition(1, 0, 19)]).unwrap_err();
        assert!(matches!(e, ClientError::Deadline(_)), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    }
}
