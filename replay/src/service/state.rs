//! The service's shared state: validation, per-actor sequence accounting (duplicates, gaps,
//! incarnations, restarts), the buffer and its rate limiter, acknowledgements, and snapshots.

use super::*;
use crate::ipc::Ack;
use crate::wire;
use replay_core::buffer::{Batch, PrioritizedBuffer};
use replay_core::ratelimit::RateLimiter;
use replay_core::record::{Reject, Shape, Transition};
use replay_core::sequence::{Admit, Sequences};
use replay_core::snapshot::{self, Accounting};

use proto::replay::{SampleReply, StatsReply};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where a transition came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    Ipc,
    Grpc,
}

/// Counters the `Stats` RPC reports.
#[derive(Clone, Debug, Default)]
pub struct ServiceStats {
    pub received_ipc: u64,
    pub received_grpc: u64,
    pub rejected: [u64; Reject::LABELS.len()],
    pub malformed_batches: u64,
    pub lost: u64,
    pub duplicates: u64,
    pub snapshots_written: u64,
    pub dead_nodes_cleaned: u64,
    /// Refused calls by [`Refusal`] (authentication failures are counted by [`Auth`] itself).
    pub refused_calls: [u64; Refusal::LABELS.len()],
}

impl ServiceStats {
    /// The counters a snapshot carries, by name.
    pub fn named(&self) -> BTreeMap<String, u64> {
        let mut m: BTreeMap<String, u64> = [
            ("received_ipc", self.received_ipc),
            ("received_grpc", self.received_grpc),
            ("malformed_batches", self.malformed_batches),
            ("lost", self.lost),
            ("duplicates", self.duplicates),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        for (l, &n) in Reject::LABELS.iter().zip(&self.rejected) {
            m.insert(format!("rejected.{l}"), n);
        }
        m
    }

    /// Counters that go on from a snapshot's (names this build does not know are ignored).
    pub fn resumed(named: &BTreeMap<String, u64>) -> ServiceStats {
        let get = |k: &str| named.get(k).copied().unwrap_or(0);
        let mut s = ServiceStats {
            received_ipc: get("received_ipc"),
            received_grpc: get("received_grpc"),
            malformed_batches: get("malformed_batches"),
            lost: get("lost"),
            duplicates: get("duplicates"),
            ..Default::default()
        };
        for (k, l) in Reject::LABELS.iter().enumerate() {
            s.rejected[k] = get(&format!("rejected.{l}"));
        }
        s
    }
}

/// Why a gRPC call was refused as a whole, for the `refused_calls` counters an operator watches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    Unauthenticated,
    InvalidSampleRequest,
    InvalidPriorityUpdate,
    BrokenPushStream,
}

impl Refusal {
    pub const LABELS: [&'static str; 4] = [
        "unauthenticated",
        "invalid_sample_request",
        "invalid_priority_update",
        "broken_push_stream",
    ];
}

pub use replay_core::sequence::MAX_SEQ_GAP;

/// The buffer plus everything guarded by the same lock.
pub struct State {
    pub buffer: PrioritizedBuffer,
    pub limiter: RateLimiter,
    pub stats: ServiceStats,
    shape: Shape,
    rng: ChaCha8Rng,
    /// Per actor: the incarnation last seen and the next expected sequence number.
    sequences: Sequences,
    /// When each actor's latest record arrived (the metrics' message age).
    last_seen: HashMap<u32, Instant>,
    /// Times the samples-per-insert limit held a batch back (shared memory or a push), and Sample
    /// calls that had to wait for it (or for the minimum size).
    pub limiter_waits: (u64, u64),
    /// gRPC pushes waiting for the limiter's room, when shared memory last wanted room, and
    /// whose turn it is when both want it (see [`State::ipc_may_take`]).
    pub grpc_waiting: u64,
    ipc_wants: Option<Instant>,
    grpc_next: bool,
    /// `actors` as the last snapshot written holds it (what a restart restores); `None` when this
    /// service writes no snapshots, so publishers keep nothing for a restart.
    durable: Option<BTreeMap<u32, (u32, u64)>>,
    /// Actors whose acknowledgement changed since the last `acks` call.
    dirty_acks: std::collections::BTreeSet<u32>,
    /// Calls the [`Auth`] interceptor refused (it runs outside the lock).
    pub auth_refused: Arc<std::sync::atomic::AtomicU64>,
    /// Calls answered with a refusal status, by gRPC code (counted at the server's edge).
    pub refused_by_code: proto::rpc::Refusals,
    pub(super) since_snapshot: u64,
    valid: Vec<Transition>,
    batch: Batch,
}

/// Result of handing a batch to [`State::ingest`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IngestOutcome {
    pub accepted: u64,
    pub rejected: [u64; Reject::LABELS.len()],
}

impl State {
    /// `restored` is the snapshot this state starts from, if any: its accounting (when the file has
    /// one) continues every actor's sequence; without it the first number seen sets the baseline.
    pub fn new(
        cfg: &ServeConfig,
        buffer: PrioritizedBuffer,
        restored: Option<Option<Accounting>>,
    ) -> Result<State, ServiceError> {
        let c = buffer.counters();
        let limiter = RateLimiter::new(cfg.rate_config(), cfg.max_sample_batch)
            .map_err(|e| ServiceError::Config(e.to_string()))?
            .with_counts(c.inserted, c.sampled);
        let acc = restored.clone().flatten().unwrap_or_default();
        Ok(State {
            buffer,
            limiter,
            stats: ServiceStats::resumed(&acc.counters),
            shape: cfg.shape(),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            sequences: Sequences::new(&acc.actors, matches!(restored, Some(None))),
            last_seen: HashMap::new(),
            limiter_waits: (0, 0),
            grpc_waiting: 0,
            ipc_wants: None,
            grpc_next: false,
            durable: cfg.snapshot.as_ref().map(|_| acc.actors.clone()),
            dirty_acks: Default::default(),
            auth_refused: Default::default(),
            refused_by_code: Default::default(),
            since_snapshot: 0,
            valid: Vec::new(),
            batch: Batch::default(),
        })
    }

    /// Validate, de-duplicate and insert a batch. Invalid records are counted per reason and logged;
    /// the rest go in.
    pub fn ingest(&mut self, ts: &[Transition], src: Source) -> IngestOutcome {
        let mut out = IngestOutcome::default();
        self.valid.clear();
        let now = Instant::now();
        let mut last_actor = None;
        for t in ts {
            if last_actor != Some(t.actor_id) {
                last_actor = Some(t.actor_id);
                self.last_seen.insert(t.actor_id, now);
            }
            match src {
                Source::Ipc => self.stats.received_ipc += 1,
                Source::Grpc => self.stats.received_grpc += 1,
            }
            // Sequence accounting first: a record that arrived is not lost, even if it is invalid.
            match self.sequences.admit(t.actor_id, t.incarnation, t.seq) {
                // A retried batch whose first copy had in fact arrived: keep the first copy.
                Admit::Duplicate => {
                    self.stats.duplicates += 1;
                    continue;
                }
                Admit::Implausible { expected } => {
                    let r = Reject::ImplausibleSeq { got: t.seq, expected };
                    self.count_reject(&mut out, t, &r);
                    continue;
                }
                Admit::New { lost } if lost > 0 => {
                    self.stats.lost += lost;
                    tracing::warn!(actor = t.actor_id, lost, got = t.seq, "sequence gap: transitions lost");
                }
                Admit::New { .. } => {}
            }
            self.dirty_acks.insert(t.actor_id);
            if let Err(r) = t.validate(&self.shape) {
                self.count_reject(&mut out, t, &r);
                continue;
            }
            self.valid.push(*t);
        }
        if !self.valid.is_empty() {
            self.buffer.insert_batch(&self.valid);
            let n = self.valid.len() as u64;
            self.limiter.inserted(n);
            self.since_snapshot += n;
            out.accepted = n;
        }
        out
    }

    /// Whether the shared-memory path (holding a batch) may insert now. When the limiter's room is
    /// short, shared memory and waiting gRPC pushes take turns: without them the ingest thread,
    /// polling every millisecond under the lock, took every bit of room the learner freed and a
    /// remote actor starved (the chaos run caught a SIGTERMed gRPC actor unable to deliver its
    /// last batch for a minute); the other way round, iceoryx2 actors starved.
    pub fn ipc_may_take(&mut self) -> bool {
        let yields = self.grpc_waiting > 0 && self.grpc_next;
        if self.limiter.can_insert(IPC_SAMPLE_MAX) && !yields {
            (self.ipc_wants, self.grpc_next) = (None, true);
            true
        } else {
            self.ipc_wants = Some(Instant::now());
            false
        }
    }

    /// Whether a waiting gRPC push of `n` records may insert now (its turn, and room for it).
    pub fn grpc_may_insert(&mut self, n: u64) -> bool {
        let ipc_waiting = self.ipc_wants.is_some_and(|t| t.elapsed() < IPC_WANT_FRESH);
        let ok = (self.grpc_next || !ipc_waiting) && self.limiter.can_insert(n);
        if ok {
            self.grpc_next = false;
        }
        ok
    }

    /// Count (and log the first few and every power of two of) one refused record.
    fn count_reject(&mut self, out: &mut IngestOutcome, t: &Transition, r: &Reject) {
        let k = Reject::LABELS.iter().position(|l| *l == r.label()).unwrap();
        out.rejected[k] += 1;
        self.stats.rejected[k] += 1;
        let n = self.stats.rejected[k];
        if n <= 5 || n.is_power_of_two() {
            tracing::warn!(
                actor = t.actor_id,
                seq = t.seq,
                reason = r.label(),
                count = n,
                "rejected transition: {r}"
            );
        }
    }

    /// Every actor seen since the service started: (id, next expected sequence number, time since
    /// its latest record).
    pub fn actors_last_seen(&self) -> Vec<(u32, u64, Duration)> {
        let mut v: Vec<_> = self
            .last_seen
            .iter()
            .map(|(&id, t)| (id, self.sequences.get(id).map_or(0, |e| e.1), t.elapsed()))
            .collect();
        v.sort_by_key(|a| a.0);
        v
    }

    /// Sample under the rate limiter; `None` when it (or the minimum size) says wait.
    pub fn try_sample(&mut self, n: usize, beta: f32) -> Result<Option<SampleReply>, replay_core::BufferError> {
        if !self.limiter.can_sample(n as u64) || self.buffer.is_empty() {
            return Ok(None);
        }
        let mut batch = std::mem::take(&mut self.batch);
        let r = self.buffer.sample_into(n, beta, &mut self.rng, &mut batch);
        let reply = r.map(|_| {
            let c = self.buffer.counters();
            SampleReply {
                batch: Some(wire::to_columns(&batch.items)),
                keys: batch.keys.clone(),
                weights: batch.weights.clone(),
                inserted: c.inserted,
                sampled: c.sampled,
            }
        });
        self.batch = batch;
        let reply = reply?;
        self.limiter.sampled(n as u64);
        Ok(Some(reply))
    }

    /// Below which number a stream's records are in the latest snapshot (a restart restores them).
    fn durable_seq(&self, actor: u32, incarnation: u32, next_seq: u64) -> u64 {
        match &self.durable {
            // Without snapshots nothing survives a restart, so nothing is worth keeping.
            None => next_seq,
            Some(d) => d.get(&actor).filter(|e| e.0 == incarnation).map_or(0, |e| e.1),
        }
    }

    /// (next expected, durable) of one stream, for a push's reply.
    pub fn stream_position(&self, actor: u32, incarnation: u32) -> (u64, u64) {
        let next = match self.sequences.get(actor) {
            Some((inc, next)) if inc == incarnation => next,
            _ => 0,
        };
        (next, self.durable_seq(actor, incarnation, next))
    }

    /// See [`replay_core::sequence::Sequences::resend_from`].
    pub fn resend_from(&self, actor: u32, incarnation: u32, seq: u64) -> Option<u64> {
        self.sequences.resend_from(actor, incarnation, seq)
    }

    /// Acknowledgements to publish: those that changed, or all of them when `all`.
    pub fn acks(&mut self, all: bool) -> Vec<Ack> {
        let ack = |actor_id: u32, (incarnation, next_seq): (u32, u64)| Ack {
            next_seq,
            durable_seq: self.durable_seq(actor_id, incarnation, next_seq),
            actor_id,
            incarnation,
        };
        let out = if all {
            self.sequences.to_map().into_iter().map(|(id, e)| ack(id, e)).collect()
        } else {
            self.dirty_acks
                .iter()
                .filter_map(|&id| self.sequences.get(id).map(|e| ack(id, e)))
                .collect()
        };
        self.dirty_acks.clear();
        out
    }

    pub fn stats_reply(&self) -> StatsReply {
        let c = self.buffer.counters();
        StatsReply {
            size: self.buffer.len() as u64,
            capacity: self.buffer.config().capacity as u64,
            inserted: c.inserted,
            sampled: c.sampled,
            evicted: c.evicted,
            priority_updates: c.priority_updates,
            stale_updates: c.stale_updates,
            rejected: Reject::LABELS
                .iter()
                .zip(self.stats.rejected)
                .map(|(l, n)| (l.to_string(), n))
                .chain(std::iter::once((
                    "malformed_batch".to_string(),
                    self.stats.malformed_batches,
                )))
                .collect(),
            lost: self.stats.lost,
            received_ipc: self.stats.received_ipc,
            received_grpc: self.stats.received_grpc,
            actors_seen: self.sequences.len() as u64,
            snapshots_written: self.stats.snapshots_written,
            total_priority: self.buffer.total_priority(),
            dead_nodes_cleaned: self.stats.dead_nodes_cleaned,
            duplicates: self.stats.duplicates,
            refused_calls: Refusal::LABELS
                .iter()
                .zip(self.refused_calls())
                .map(|(l, n)| (l.to_string(), n))
                .collect(),
            refused_by_code: self.refused_by_code.by_code().into_iter().collect(),
        }
    }

    /// Refused calls by [`Refusal::LABELS`], authentication failures included.
    pub fn refused_calls(&self) -> [u64; Refusal::LABELS.len()] {
        let mut r = self.stats.refused_calls;
        r[Refusal::Unauthenticated as usize] += self.auth_refused.load(Ordering::Relaxed);
        r
    }

    /// What a snapshot keeps beside the buffer.
    pub fn accounting(&self) -> Accounting {
        Accounting {
            actors: self.sequences.to_map(),
            counters: self.stats.named(),
        }
    }

    /// Count one refused call.
    pub fn refuse(&mut self, why: Refusal) {
        self.stats.refused_calls[why as usize] += 1;
    }
}

pub type Shared = Arc<Mutex<State>>;

/// The most records in one shared-memory sample (the room the ipc path asks for).
const IPC_SAMPLE_MAX: u64 = 64;
/// Shared memory that wanted room this recently is still waiting (its loop asks every ~1 ms).
const IPC_WANT_FRESH: Duration = Duration::from_millis(10);

// ---- snapshots ------------------------------------------------------------------------------------

/// Encode under the lock, write outside it; once the file is durable, acknowledge every actor's
/// accounting as of that moment (publishers may then forget what it covers).
pub fn snapshot(shared: &Shared, path: &Path) -> Result<usize, ServiceError> {
    let (bytes, acc) = {
        let mut st = shared.lock().unwrap();
        st.since_snapshot = 0;
        let acc = st.accounting();
        (snapshot::encode(&st.buffer, &acc), acc)
    };
    files::write_atomic(path, &bytes).map_err(|e| ServiceError::Write {
        path: path.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    })?;
    let mut st = shared.lock().unwrap();
    st.stats.snapshots_written += 1;
    if st.durable.is_some() {
        st.dirty_acks.extend(acc.actors.keys().copied());
        st.durable = Some(acc.actors);
    }
    Ok(bytes.len())
}

/// Load a snapshot, refusing anything truncated, corrupt, or incompatible with `cfg`. The
/// accounting is `None` for a snapshot written before it was part of the file.
pub fn restore(cfg: &ServeConfig, path: &Path) -> Result<(PrioritizedBuffer, Option<Accounting>), ServiceError> {
    let refuse = |reason: String| ServiceError::Restore {
        path: path.display().to_string(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|source| ServiceError::Read {
        path: path.display().to_string(),
        source,
    })?;
    let (buf, acc) = snapshot::decode(&bytes).map_err(|e| refuse(e.to_string()))?;
    let bc = buf.config();
    if bc.capacity != cfg.capacity {
        return Err(refuse(format!(
            "snapshot capacity {} differs from configured {}",
            bc.capacity, cfg.capacity
        )));
    }
    let shape = cfg.shape();
    let first = buf.counters().inserted.saturating_sub(buf.len() as u64);
    for k in first..first + buf.len() as u64 {
        if let Some(t) = buf.get(k) {
            t.validate(&shape)
                .map_err(|r| refuse(format!("item {k} does not fit this configuration: {r}")))?;
        }
    }
    Ok((buf, acc))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn state() -> State {
        let cfg = ServeConfig {
            capacity: 10_000,
            ..ServeConfig::default()
        };
        let buf = PrioritizedBuffer::new(cfg.buffer_config()).unwrap();
        State::new(&cfg, buf, None).unwrap()
    }

    fn snapshotting() -> ServeConfig {
        ServeConfig {
            capacity: 10_000,
            snapshot: Some(PathBuf::from("unused.snap")),
            ..ServeConfig::default()
        }
    }

    /// What `snapshot` captures and what `start` restores, without the file.
    fn restart(st: &State, cfg: &ServeConfig) -> State {
        let (buf, acc) = snapshot::decode(&snapshot::encode(&st.buffer, &st.accounting())).unwrap();
        State::new(cfg, buf, Some(acc)).unwrap()
    }

    #[test]
    fn shared_memory_and_waiting_grpc_pushes_take_turns() {
        let mut st = state();
        // Alone, shared memory never waits.
        assert!(st.ipc_may_take() && st.ipc_may_take());
        // A gRPC push waits: it goes next, then shared memory, then the push again.
        st.grpc_waiting = 1;
        assert!(!st.ipc_may_take(), "shared memory yields to the waiting push");
        assert!(st.grpc_may_insert(10));
        assert!(!st.grpc_may_insert(10), "shared memory just wanted room: its turn");
        assert!(st.ipc_may_take());
        assert!(!st.ipc_may_take());
        assert!(st.grpc_may_insert(10));
        st.grpc_waiting = 0;
        assert!(st.ipc_may_take(), "no push waiting: shared memory takes at once");
    }

    #[test]
    fn acks_say_durable_only_what_a_snapshot_holds() {
        let cfg = snapshotting();
        let mut st = State::new(&cfg, PrioritizedBuffer::new(cfg.buffer_config()).unwrap(), None).unwrap();
        st.ingest(&(0..30).map(|i| rec(2, 5, i)).collect::<Vec<_>>(), Source::Ipc);
        let a = st.acks(true)[0];
        assert_eq!((a.next_seq, a.durable_seq), (30, 0));
        // Without snapshots, everything taken is as durable as it gets.
        let mut plain = state();
        plain.ingest(&[rec(2, 5, 0)], Source::Ipc);
        assert_eq!(plain.acks(true)[0].durable_seq, 1);
    }

    /// A service restored from its snapshot continues every actor's sequence: the copies an actor
    /// sends again are duplicates up to the snapshot and new after it; a real gap is still loss.
    #[test]
    fn a_restored_service_counts_resent_copies_and_real_gaps() {
        let cfg = snapshotting();
        let mut st = State::new(&cfg, PrioritizedBuffer::new(cfg.buffer_config()).unwrap(), None).unwrap();
        st.ingest(&(0..40).map(|i| rec(1, 9, i)).collect::<Vec<_>>(), Source::Ipc);
        let mut back = restart(&st, &cfg);
        assert_eq!(back.acks(true)[0].durable_seq, 40);
        assert_eq!(back.stats.received_ipc, 40);
        // (The old service took 40..60 after its snapshot and died.) The actor resends 30..60.
        let o = back.ingest(&(30..60).map(|i| rec(1, 9, i)).collect::<Vec<_>>(), Source::Ipc);
        assert_eq!((o.accepted, back.stats.duplicates, back.stats.lost), (20, 10, 0));
        assert_eq!(back.stats.received_ipc, 70);
        assert_eq!(back.buffer.len(), 60);
        back.ingest(&[rec(1, 9, 65)], Source::Ipc);
        assert_eq!(back.stats.lost, 5);
    }

    #[test]
    fn an_older_snapshot_without_accounting_sets_a_baseline() {
        let st = state();
        let mut back = State::new(&snapshotting(), st.buffer.clone(), Some(None)).unwrap();
        back.ingest(&[rec(4, 1, 500), rec(4, 1, 501)], Source::Ipc);
        assert_eq!((back.stats.lost, back.buffer.len()), (0, 2));
    }

    fn rec(actor: u32, incarnation: u32, seq: u64) -> Transition {
        let s = vec![0.5f32; ServeConfig::default().obs_dim];
        let mut t = Transition::from_parts(&s, &s);
        (t.actor_id, t.incarnation, t.seq) = (actor, incarnation, seq);
        t
    }

    fn implausible(st: &State) -> u64 {
        st.stats.rejected[Reject::LABELS.iter().position(|l| *l == "implausible_seq").unwrap()]
    }

    #[test]
    fn hostile_sequence_numbers_are_refused_and_move_nothing() {
        let mut st = state();
        assert_eq!(st.ingest(&[rec(0, 1, 0), rec(0, 1, 1)], Source::Grpc).accepted, 2);
        for seq in [1_000_000_000_000, u64::MAX, 2 + MAX_SEQ_GAP + 1] {
            assert_eq!(st.ingest(&[rec(0, 1, seq)], Source::Grpc).accepted, 0, "seq {seq}");
        }
        assert_eq!((st.stats.lost, implausible(&st)), (0, 3));
        // The stream goes on where it was: the next number is taken, a replay of 0 is a duplicate.
        assert_eq!(st.ingest(&[rec(0, 1, 2)], Source::Grpc).accepted, 1);
        assert_eq!(st.ingest(&[rec(0, 1, 0)], Source::Grpc).accepted, 0);
        assert_eq!(st.stats.duplicates, 1);
        // A real gap within the bound is loss.
        assert_eq!(st.ingest(&[rec(0, 1, 10)], Source::Grpc).accepted, 1);
        assert_eq!(st.stats.lost, 7);
    }

    /// A restarted actor (new incarnation, sequence numbers from 0 again) is a new stream, not a
    /// retry of the old one, on either front end.
    #[test]
    fn a_new_incarnation_starts_again_at_zero() {
        let mut st = state();
        let first: Vec<Transition> = (0..50).map(|i| rec(3, 7, i)).collect();
        assert_eq!(st.ingest(&first, Source::Grpc).accepted, 50);
        let again: Vec<Transition> = (0..20).map(|i| rec(3, 8, i)).collect();
        assert_eq!(st.ingest(&again, Source::Grpc).accepted, 20);
        assert_eq!((st.stats.duplicates, st.stats.lost, st.buffer.len()), (0, 0, 70));
        // Through the gRPC columns too: the incarnation travels.
        let back = wire::from_columns(&wire::to_columns(&again)).unwrap();
        assert!(back.iter().all(|t| t.incarnation == 8));
    }

    proptest! {
        /// Any stream of (actor, incarnation, seq), hostile numbers included: every record is
        /// counted exactly once as accepted, duplicate or refused; `lost` never decreases and stays
        /// within what the bound allows; nothing panics or wraps.
        #[test]
        fn accounting_stays_consistent_for_any_stream(
            ops in prop::collection::vec(
                (0u32..3, 0u32..3, prop_oneof![0u64..40, any::<u64>(), Just(u64::MAX)]),
                1..150,
            )
        ) {
            let mut st = state();
            let (mut accepted, mut rejected, mut lost) = (0u64, 0u64, 0u64);
            for &(a, inc, seq) in &ops {
                let o = st.ingest(&[rec(a, inc, seq)], Source::Ipc);
                accepted += o.accepted;
                rejected += o.rejected.iter().sum::<u64>();
                prop_assert!(st.stats.lost >= lost);
                prop_assert!(st.stats.lost - lost <= MAX_SEQ_GAP);
                lost = st.stats.lost;
            }
            prop_assert_eq!(accepted + rejected + st.stats.duplicates, ops.len() as u64);
            prop_assert_eq!(st.buffer.len() as u64, accepted);
            prop_assert_eq!(st.stats.received_ipc, ops.len() as u64);
        }
    }
}
