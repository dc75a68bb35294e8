//! The replay service's gRPC API (`Sample`, `UpdatePriorities`, `Stats`, `Push`) over the shared state.

use super::*;
use crate::wire;
use proto::replay::replay_server::Replay;
use proto::replay::{
    PushReply, PushRequest, SampleReply, SampleRequest, StatsReply, StatsRequest, UpdatePrioritiesReply,
    UpdatePrioritiesRequest,
};
use proto::tonic::{self, Request, Response, Status, Streaming};
use replay_core::record::Reject;
use std::time::{Duration, Instant};

/// A push waiting for the rate limiter's room, counted in `State::grpc_waiting` while it waits,
/// so the shared-memory path gives it turns (`State::ipc_may_take`).
struct Waiting<'a>(&'a Shared);

impl<'a> Waiting<'a> {
    fn new(shared: &'a Shared) -> Waiting<'a> {
        let mut st = shared.lock().unwrap();
        st.limiter_waits.0 += 1;
        st.grpc_waiting += 1;
        Waiting(shared)
    }
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.lock().unwrap().grpc_waiting -= 1;
    }
}

#[derive(Clone)]
pub struct ReplayGrpc {
    pub(super) shared: Shared,
    pub(super) max_batch: usize,
}

#[tonic::async_trait]
impl Replay for ReplayGrpc {
    async fn sample(&self, req: Request<SampleRequest>) -> Result<Response<SampleReply>, Status> {
        let r = req.into_inner();
        let n = r.batch_size as usize;
        let bad = |m: String| {
            self.shared.lock().unwrap().refuse(Refusal::InvalidSampleRequest);
            Err(Status::invalid_argument(m))
        };
        if n == 0 || n > self.max_batch {
            return bad(format!("batch_size must be in 1..={}, got {n}", self.max_batch));
        }
        if !(r.beta.is_finite() && (0.0..=1.0).contains(&r.beta)) {
            return bad(format!("beta must lie in [0, 1], got {}", r.beta));
        }
        let t0 = Instant::now();
        let deadline = t0 + Duration::from_millis(r.wait_ms.min(60_000) as u64);
        let mut waited = false;
        loop {
            if let Some(reply) = self
                .shared
                .lock()
                .unwrap()
                .try_sample(n, r.beta)
                .map_err(|e| Status::invalid_argument(e.to_string()))?
            {
                super::scrape::sample_took(t0.elapsed());
                return Ok(Response::new(reply));
            }
            if !std::mem::replace(&mut waited, true) {
                self.shared.lock().unwrap().limiter_waits.1 += 1;
            }
            if Instant::now() >= deadline {
                let st = self.shared.lock().unwrap();
                let (ins, smp) = st.limiter.counts();
                return Err(Status::unavailable(format!(
                    "cannot sample {n} yet: {} stored, {ins} inserted and {smp} sampled so far (minimum size or samples-per-insert limit)",
                    st.buffer.len()
                )));
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }

    async fn update_priorities(
        &self,
        req: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesReply>, Status> {
        let r = req.into_inner();
        let t0 = Instant::now();
        let mut st = self.shared.lock().unwrap();
        match st.buffer.update_priorities(&r.keys, &r.priorities) {
            Ok((applied, stale)) => {
                super::scrape::update_priorities_took(t0.elapsed());
                Ok(Response::new(UpdatePrioritiesReply { applied, stale }))
            }
            Err(e) => {
                st.refuse(Refusal::InvalidPriorityUpdate);
                Err(Status::invalid_argument(e.to_string()))
            }
        }
    }

    async fn stats(&self, _req: Request<StatsRequest>) -> Result<Response<StatsReply>, Status> {
        Ok(Response::new(self.shared.lock().unwrap().stats_reply()))
    }

    async fn push(&self, req: Request<Streaming<PushRequest>>) -> Result<Response<PushReply>, Status> {
        let mut stream = req.into_inner();
        let mut reply = PushReply::default();
        let mut rejected = [0u64; Reject::LABELS.len()];
        loop {
            let msg = match stream.message().await {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(e) => {
                    // Oversized, truncated or not protobuf: what arrived before it stays ingested.
                    self.shared.lock().unwrap().refuse(Refusal::BrokenPushStream);
                    tracing::warn!("refused a push stream: {e}");
                    return Err(e);
                }
            };
            let cols = msg.batch.unwrap_or_default();
            let ts = match wire::from_columns(&cols) {
                Ok(ts) => ts,
                Err(e) => {
                    self.shared.lock().unwrap().stats.malformed_batches += 1;
                    tracing::warn!("refused malformed push batch: {e}");
                    return Err(Status::invalid_argument(format!("malformed batch: {e}")));
                }
            };
            // Respect the rate limiter: wait (without holding the lock) until inserts are allowed, but
            // not forever (a finished learner samples no more): the client retries, and records that
            // did arrive are recognised as duplicates by their sequence numbers.
            let t0 = std::time::Instant::now();
            let mut waiting: Option<Waiting> = None;
            while !self.shared.lock().unwrap().grpc_may_insert(ts.len() as u64) {
                if waiting.is_none() {
                    waiting = Some(Waiting::new(&self.shared));
                }
                if t0.elapsed() > Duration::from_secs(2) {
                    return Err(Status::unavailable(
                        "the samples-per-insert limit holds inserts back (the learner is behind); retry",
                    ));
                }
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
            let mut st = self.shared.lock().unwrap();
            if let Some(t) = ts.first() {
                reply.resend_from = if msg.accept_gap {
                    None
                } else {
                    st.resend_from(t.actor_id, t.incarnation, t.seq)
                };
                if let Some(from) = reply.resend_from {
                    // Restored from a snapshot older than what it had acknowledged: ask for the
                    // rest again instead of counting it lost (the pusher kept copies).
                    tracing::info!(actor = t.actor_id, from, got = t.seq, "asking a pusher to resend");
                    (reply.next_seq, reply.durable_seq) = st.stream_position(t.actor_id, t.incarnation);
                    break;
                }
            }
            let out = st.ingest(&ts, Source::Grpc);
            if let Some(t) = ts.last() {
                (reply.next_seq, reply.durable_seq) = st.stream_position(t.actor_id, t.incarnation);
            }
            drop(st);
            drop(waiting);
            reply.accepted += out.accepted;
            for (k, n) in out.rejected.iter().enumerate() {
                rejected[k] += n;
                reply.rejected += n;
            }
        }
        reply.rejected_by_reason = Reject::LABELS
            .iter()
            .zip(rejected)
            .filter(|(_, n)| *n > 0)
            .map(|(l, n)| (l.to_string(), n))
            .collect();
        Ok(Response::new(reply))
    }
}
