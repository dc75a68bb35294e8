//! The actor side of the replay ingest path: publish transitions to the replay service over iceoryx2
//! shared memory, with acknowledged delivery, bounded blocking and dead-node cleanup.
//!
//! Guarantees: `push_batch` returns `Ok` only once the batch sits in the service's receive queue
//! (delivered to at least one subscriber). While the queue is full it blocks up to
//! `block_timeout`; a service that died is detected (its node is cleaned up) and reported as an error
//! within `connect_timeout` instead of hanging. A publisher never sends before the service's
//! subscriber exists (the handshake): a send that reached nobody is retried, never counted.
//! Until the service acknowledges a transition as durable (in a snapshot written since), the
//! publisher keeps a copy; when the service restarts (a new subscriber appears) it sends those
//! copies again before anything new, so a service restored from its snapshot loses nothing.
//!
//! **API boundary**: this module and `ipc` are the only ones that touch iceoryx2.

use crate::ipc::{Ack, Shm};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use replay_core::record::Transition;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// Most transitions a publisher keeps for resending after a service restart (~40 MB); beyond it
/// the oldest are dropped and counted in [`Publisher::unretained`].
pub const MAX_RETAINED: usize = 1 << 17;

/// Where and how to publish.
#[derive(Clone, Debug, PartialEq)]
pub struct IngestConfig {
    /// iceoryx2 service name of the transition stream.
    pub service: String,
    /// Largest number of transitions in one shared-memory sample.
    pub max_batch: usize,
    /// Longest a push waits for room in the service's queue before giving up with an error.
    pub block_timeout: Duration,
    /// Longest a push waits for a (re)started service to appear.
    pub connect_timeout: Duration,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            service: DEFAULT_SERVICE.to_string(),
            max_batch: 64,
            block_timeout: Duration::from_secs(2),
            connect_timeout: Duration::from_secs(5),
        }
    }
}

/// Default iceoryx2 service name of the transition stream (the wake-up event adds `/wake`).
pub const DEFAULT_SERVICE: &str = "ubrl/replay/transitions/v1";

/// Sizing shared by the service (which creates the iceoryx2 services) and publishers (which open them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ServiceSizing {
    pub max_publishers: usize,
    pub subscriber_buffer: usize,
}

impl Default for ServiceSizing {
    fn default() -> Self {
        ServiceSizing {
            max_publishers: 64,
            subscriber_buffer: 256,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("invalid iceoryx2 service name {0:?}")]
    BadName(String),
    #[error("no replay service on {service:?} after {waited:?} (is `replay serve` running?)")]
    NoService { service: String, waited: Duration },
    #[error("the replay service did not take the batch within {0:?} (queue full or service gone)")]
    Timeout(Duration),
    #[error("the replay service acknowledged {acked} of {sent} transitions within {waited:?}")]
    Unacknowledged { sent: u64, acked: u64, waited: Duration },
    #[error("batch of {got} exceeds max_batch {max}")]
    TooLarge { got: usize, max: usize },
    #[error("iceoryx2 error: {0}")]
    Ipc(String),
}

fn ipc<E: std::fmt::Debug>(e: E) -> IngestError {
    IngestError::Ipc(format!("{e:?}"))
}

struct Ports {
    // Field order matters: ports drop before their services and node.
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [Shm], ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    acks: iceoryx2::port::subscriber::Subscriber<ipc::Service, [Ack], ()>,
    service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [Shm], ()>,
}

/// Publishes one actor's transitions. Stamps `actor_id` and consecutive `seq` numbers itself, so the
/// service can prove nothing was lost.
pub struct Publisher {
    cfg: IngestConfig,
    actor_id: u32,
    incarnation: u32,
    next_seq: u64,
    /// Highest `next_seq` the service has acknowledged for this incarnation.
    acked: u64,
    /// Highest `durable_seq` acknowledged: below it, a restarted service restores what it had.
    durable: u64,
    /// Copies of the transitions from `durable` to `next_seq`, stamped, oldest first.
    retained: VecDeque<Transition>,
    /// The service's subscriber ports seen so far; a new one means the service restarted.
    subscribers: Vec<u128>,
    /// A restarted service was seen: resend `retained` before anything new.
    resend_due: bool,
    ports: Option<Ports>,
    node: Node<ipc::Service>,
    last_notify: Instant,
    /// Batches that needed a retry after a timeout or reconnect.
    pub retries: u64,
    /// Dead iceoryx2 nodes this publisher removed.
    pub dead_nodes_cleaned: u64,
    /// Transitions sent again to a restarted service.
    pub resent: u64,
    /// Transitions dropped from the resend copy because it was full (lost if the service restarts
    /// before the next snapshot).
    pub unretained: u64,
}

/// Keep iceoryx2's own console logger to real problems (it warns about running on its built-in
/// default config, which is what we intend).
pub fn quiet_iceoryx2_logs() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| set_log_level(LogLevel::Error));
}

/// One iceoryx2 node on this machine.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeInfo {
    pub name: String,
    pub alive: bool,
}

/// Every iceoryx2 node on this machine, by name, and whether its process is alive.
pub fn nodes() -> Vec<NodeInfo> {
    use iceoryx2::node::NodeView;
    let mut out = Vec::new();
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        let (name, alive) = match &state {
            NodeState::Alive(v) => (v.details().as_ref().map(|d| d.name().to_string()), true),
            NodeState::Dead(v) => (v.details().as_ref().map(|d| d.name().to_string()), false),
            _ => (None, false),
        };
        out.push(NodeInfo {
            name: name.unwrap_or_default(),
            alive,
        });
        CallbackProgression::Continue
    });
    out
}

/// iceoryx2 artefacts on this machine: shared-memory segments (except the one global management
/// segment iceoryx2 keeps per machine) and node/service entries. Tests compare these before and
/// after to prove nothing was left behind.
pub fn artefacts() -> std::collections::BTreeSet<String> {
    let mut out = std::collections::BTreeSet::new();
    if let Ok(rd) = std::fs::read_dir("/dev/shm") {
        for e in rd.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if n.starts_with("iox2_") && !n.ends_with("global_mgmt") {
                out.insert(format!("/dev/shm/{n}"));
            }
        }
    }
    for dir in ["/tmp/iceoryx2/nodes", "/tmp/iceoryx2/services"] {
        if let Ok(rd) = std::fs::read_dir(dir) {
            for e in rd.flatten() {
                out.insert(format!("{dir}/{}", e.file_name().to_string_lossy()));
            }
        }
    }
    out
}

/// Artefacts present now that were not in `before`, after cleaning up dead nodes and giving exiting
/// processes up to `wait` (empty means nothing was left behind).
pub fn leftovers(before: &std::collections::BTreeSet<String>, wait: Duration) -> Vec<String> {
    let t0 = Instant::now();
    loop {
        clean_dead_nodes();
        let new: Vec<String> = artefacts().difference(before).cloned().collect();
        if new.is_empty() || t0.elapsed() >= wait {
            return new;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The iceoryx2 node name of actor `id` (so tools and tests can find it).
pub fn actor_node_name(id: u32) -> String {
    format!("ubrl-actor-{id}")
}

/// A random, non-zero id for one start of a publisher.
pub(crate) fn new_incarnation() -> u32 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    (h.finish() as u32).max(1)
}

impl Drop for Publisher {
    fn drop(&mut self) {
        // Best effort: give the service a moment to take what is still queued on our port.
        if self.ports.is_some() && self.acked < self.next_seq {
            let _ = self.flush(Duration::from_secs(1));
        }
    }
}

/// Append copies of `ts` to a writer's resend copies (either transport), dropping the oldest past
/// [`MAX_RETAINED`] and counting them in `unretained` (warned about once).
pub(crate) fn keep_copies(retained: &mut VecDeque<Transition>, ts: &[Transition], unretained: &mut u64, actor: u32) {
    retained.extend(ts.iter().copied());
    while retained.len() > MAX_RETAINED {
        retained.pop_front();
        if *unretained == 0 {
            tracing::warn!(
                actor,
                "{MAX_RETAINED} transitions await a snapshot: older ones are no longer kept for a service restart"
            );
        }
        *unretained += 1;
    }
}

/// Remove the resources of iceoryx2 nodes whose process died. Returns how many were cleaned.
pub fn clean_dead_nodes() -> u64 {
    let mut n = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                n += 1;
            }
        }
        CallbackProgression::Continue
    });
    n
}

/// Samples of acknowledgements each publisher's subscriber keeps (older ones are overwritten).
pub(crate) const ACK_BUFFER: usize = 8;

/// The three iceoryx2 services of one stream: data, wake-up event, acknowledgements.
pub(crate) fn service_names(base: &str) -> Result<(ServiceName, ServiceName, ServiceName), IngestError> {
    let name = |n: String| ServiceName::new(&n).map_err(|_| IngestError::BadName(n.clone()));
    Ok((
        name(base.to_string())?,
        name(format!("{base}/wake"))?,
        name(format!("{base}/acks"))?,
    ))
}

impl Publisher {
    /// Open the transition stream as actor `actor_id`. Waits up to `connect_timeout` for the service.
    pub fn connect(cfg: IngestConfig, actor_id: u32) -> Result<Publisher, IngestError> {
        quiet_iceoryx2_logs();
        let name = NodeName::new(&actor_node_name(actor_id)).map_err(ipc)?;
        let node = NodeBuilder::new()
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ipc)?;
        let mut p = Publisher {
            cfg,
            actor_id,
            incarnation: new_incarnation(),
            next_seq: 0,
            acked: 0,
            durable: 0,
            retained: VecDeque::new(),
            subscribers: Vec::new(),
            resend_due: false,
            ports: None,
            node,
            last_notify: Instant::now(),
            retries: 0,
            dead_nodes_cleaned: 0,
            resent: 0,
            unretained: 0,
        };
        p.ensure_connected()?;
        Ok(p)
    }

    pub fn actor_id(&self) -> u32 {
        self.actor_id
    }

    /// This start's stream id (a restarted actor is a new stream).
    pub fn incarnation(&self) -> u32 {
        self.incarnation
    }

    /// Sequence number the next transition will carry (= transitions delivered so far).
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    fn open_ports(&self) -> Result<Option<Ports>, IngestError> {
        let (data, wake, ack_name) = service_names(&self.cfg.service)?;
        let service = match self.node.service_builder(&data).publish_subscribe::<[Shm]>().open() {
            Ok(s) => s,
            Err(_) => return Ok(None),
        };
        let event = match self.node.service_builder(&wake).event().open() {
            Ok(e) => e,
            Err(_) => return Ok(None),
        };
        let ack_service = match self.node.service_builder(&ack_name).publish_subscribe::<[Ack]>().open() {
            Ok(s) => s,
            Err(_) => return Ok(None),
        };
        let acks = ack_service
            .subscriber_builder()
            .buffer_size(ACK_BUFFER)
            .create()
            .map_err(ipc)?;
        let timeout = self.cfg.block_timeout;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(self.cfg.max_batch)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info| {
                // Block while the service drains its queue, but never forever: a subscriber that died
                // with a full queue would otherwise hang this actor.
                if info.elapsed_time < timeout {
                    BackpressureAction::Retry
                } else {
                    BackpressureAction::DiscardDataAndFail
                }
            })
            .create()
            .map_err(ipc)?;
        let notifier = event.notifier_builder().create().map_err(ipc)?;
        Ok(Some(Ports {
            publisher,
            notifier,
            acks,
            service,
        }))
    }

    /// Wait (bounded) until the service exists and its subscriber is connected.
    fn ensure_connected(&mut self) -> Result<(), IngestError> {
        let t0 = Instant::now();
        loop {
            if self.ports.is_none() {
                self.ports = self.open_ports()?;
                if self.ports.is_some() && self.next_seq > 0 {
                    // Reopened after a service went away: what it had not made durable died with it.
                    self.resend_due = true;
                }
            }
            if let Some(p) = &self.ports {
                if p.service.dynamic_config().number_of_subscribers() > 0 {
                    p.publisher.update_connections().map_err(ipc)?;
                    self.watch_subscribers();
                    return Ok(());
                }
            }
            if t0.elapsed() >= self.cfg.connect_timeout {
                return Err(IngestError::NoService {
                    service: self.cfg.service.clone(),
                    waited: self.cfg.connect_timeout,
                });
            }
            self.dead_nodes_cleaned += clean_dead_nodes();
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Publish one transition (see [`push_batch`](Self::push_batch)).
    pub fn push(&mut self, t: &Transition) -> Result<(), IngestError> {
        self.push_batch(std::slice::from_ref(t))
    }

    /// Publish up to `max_batch` transitions as one shared-memory sample. On `Ok` every one of them is
    /// in the service's queue; on `Err` none is, and the same batch may be pushed again (sequence
    /// numbers are only consumed on success).
    pub fn push_batch(&mut self, ts: &[Transition]) -> Result<(), IngestError> {
        if ts.is_empty() {
            return Ok(());
        }
        if ts.len() > self.cfg.max_batch {
            return Err(IngestError::TooLarge {
                got: ts.len(),
                max: self.cfg.max_batch,
            });
        }
        self.ensure_connected()?;
        self.take_acks();
        self.resend_if_due()?;
        let (seq0, actor, incarnation) = (self.next_seq, self.actor_id, self.incarnation);
        let stamped: Vec<Transition> = ts
            .iter()
            .enumerate()
            .map(|(i, t)| Transition {
                actor_id: actor,
                incarnation,
                seq: seq0 + i as u64,
                ..*t
            })
            .collect();
        self.send(&stamped)?;
        self.next_seq += ts.len() as u64;
        self.retain(&stamped);
        Ok(())
    }

    /// Keep copies until the service says they are durable.
    fn retain(&mut self, ts: &[Transition]) {
        keep_copies(&mut self.retained, ts, &mut self.unretained, self.actor_id);
    }

    /// After a service restart, send every retained copy again (in order, before anything new;
    /// the service counts those it restored as duplicates and stores the rest).
    fn resend_if_due(&mut self) -> Result<(), IngestError> {
        while self.resend_due {
            self.resend_due = false;
            let copies: Vec<Transition> = self.retained.iter().copied().collect();
            if let Some(first) = copies.first() {
                tracing::warn!(
                    actor = self.actor_id,
                    from = first.seq,
                    "the replay service restarted: sending {} transitions it may not have kept again",
                    copies.len()
                );
                self.acked = self.acked.min(first.seq);
            }
            for chunk in copies.chunks(self.cfg.max_batch) {
                if let Err(e) = self.send(chunk) {
                    self.resend_due = true;
                    return Err(e);
                }
                self.resent += chunk.len() as u64;
            }
        }
        Ok(())
    }

    /// One shared-memory sample of already stamped transitions, retried until a subscriber took it.
    fn send(&mut self, ts: &[Transition]) -> Result<(), IngestError> {
        let deadline = Instant::now() + self.cfg.block_timeout + self.cfg.connect_timeout;
        loop {
            self.ensure_connected()?;
            let ports = self.ports.as_ref().unwrap();
            let sample = ports.publisher.loan_slice_uninit(ts.len()).map_err(ipc)?;
            let sample = sample.write_from_fn(|i| Shm(ts[i]));
            let outcome = sample.send();
            if let Ok(n) = outcome {
                if n > 0 {
                    self.wake();
                    return Ok(());
                }
            }
            // Not delivered: either nobody took it (the subscriber has not attached this connection
            // yet, or left), or the queue stayed full for `block_timeout`. Keep this port: samples
            // already queued on its connection live as long as it does, so dropping it would lose
            // them. Only a subscriber that is gone for good makes us reconnect.
            self.retries += 1;
            self.dead_nodes_cleaned += clean_dead_nodes();
            if ports.service.dynamic_config().number_of_subscribers() == 0 {
                self.ports = None;
            }
            if Instant::now() >= deadline {
                tracing::warn!(
                    actor = self.actor_id,
                    seq = ts[0].seq,
                    "giving up on a batch: {outcome:?}"
                );
                return Err(IngestError::Timeout(self.cfg.block_timeout));
            }
            if outcome.is_ok() {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }

    /// Note the service's subscriber ports; one never seen before (after others were) is a
    /// restarted service, which holds nothing of ours beyond its snapshot.
    fn watch_subscribers(&mut self) {
        let Some(p) = &self.ports else { return };
        // Called in the actor's wait loop: compare in place, allocate only for a new port.
        let (known, had_data) = (&mut self.subscribers, self.next_seq > 0);
        let mut restarted = false;
        p.service.dynamic_config().list_subscribers(|d| {
            let id = d.subscriber_id.value();
            if !known.contains(&id) {
                restarted |= !known.is_empty() && had_data;
                known.push(id);
            }
            CallbackProgression::Continue
        });
        self.resend_due |= restarted;
    }

    /// Read every acknowledgement waiting for this incarnation.
    fn take_acks(&mut self) {
        if let Some(p) = &self.ports {
            while let Ok(Some(sample)) = p.acks.receive() {
                for a in sample.iter() {
                    if a.actor_id == self.actor_id && a.incarnation == self.incarnation {
                        self.acked = self.acked.max(a.next_seq);
                        self.durable = self.durable.max(a.durable_seq.min(a.next_seq));
                    }
                }
            }
        }
        while self.retained.front().is_some_and(|t| t.seq < self.durable) {
            self.retained.pop_front();
        }
    }

    /// Whether a service is attached right now (a blocked push then means "held back", not "gone").
    pub fn service_present(&self) -> bool {
        self.ports
            .as_ref()
            .is_some_and(|p| p.service.dynamic_config().number_of_subscribers() > 0)
    }

    /// Transitions pushed but not yet acknowledged by the service (still queued in shared memory).
    /// Actors wait while this is large: it is how the service's rate limiter reaches the acting loop.
    /// After a service restart it is 0: what the old service held is resent by the next push or
    /// flush, and waiting for its acknowledgement would wait forever.
    pub fn unacked(&mut self) -> u64 {
        self.take_acks();
        self.watch_subscribers();
        if self.resend_due {
            return 0;
        }
        self.next_seq.saturating_sub(self.acked)
    }

    /// Wait until the service acknowledges every transition pushed so far (it has taken them out of
    /// its queue and accounted for them). Call before exiting: what sits in shared memory lives only as
    /// long as this publisher's port.
    pub fn flush(&mut self, timeout: Duration) -> Result<(), IngestError> {
        let t0 = Instant::now();
        loop {
            self.take_acks();
            self.watch_subscribers();
            if self.resend_due && self.ports.is_some() {
                self.resend_if_due()?;
            }
            if self.acked >= self.next_seq {
                return Ok(());
            }
            if t0.elapsed() >= timeout {
                return Err(IngestError::Unacknowledged {
                    sent: self.next_seq,
                    acked: self.acked,
                    waited: timeout,
                });
            }
            if let Some(p) = &self.ports {
                let _ = p.notifier.notify();
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Wake the service's ingest thread; rate-limited so small pushes do not cost a syscall each (the
    /// service also polls every few milliseconds, which bounds the latency of a skipped wake-up).
    fn wake(&mut self) {
        if self.last_notify.elapsed() >= Duration::from_micros(500) {
            if let Some(p) = &self.ports {
                let _ = p.notifier.notify();
            }
            self.last_notify = Instant::now();
        }
    }
}
