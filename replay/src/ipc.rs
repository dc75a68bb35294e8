//! The service side of the iceoryx2 ingest path: create the transition stream and its wake-up
//! event, then drain them on a WaitSet (woken by publishers' notifications, plus a short interval so a
//! skipped notification costs at most a couple of milliseconds, never a busy loop).
//!
//! **API boundary**: with `ingest`, the only module that touches iceoryx2.

use crate::ingest::{clean_dead_nodes, service_names, IngestError, ServiceSizing, ACK_BUFFER};
use iceoryx2::prelude::*;
use replay_core::record::Transition;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The service's acknowledgement to one publisher: everything of `incarnation` below `next_seq`
/// has arrived, and everything below `durable_seq` is in the last snapshot written (a restart
/// restores it; the publisher keeps the rest to send again). Published on `<service>/acks`,
/// latest value wins.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(C)]
pub struct Ack {
    pub next_seq: u64,
    pub durable_seq: u64,
    pub actor_id: u32,
    pub incarnation: u32,
}

const _: () = assert!(std::mem::size_of::<Ack>() == 24);

/// A transition as it crosses shared memory: [`Transition`]'s layout under iceoryx2's type name.
/// A wrapper because the orphan rule keeps iceoryx2's trait off the pure core's type.
#[derive(Clone, Copy, Debug)]
#[repr(transparent)]
pub struct Shm(pub Transition);

/// The transitions a shared-memory sample holds.
pub fn transitions(s: &[Shm]) -> &[Transition] {
    // SAFETY: `Shm` is `repr(transparent)` over `Transition`: same size, alignment and layout.
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<Transition>(), s.len()) }
}

// SAFETY: `Transition` and `Ack` are `#[repr(C)]` plain data (numbers and fixed arrays, no
// pointers), their sizes are asserted, and the names change with the layout (`record`'s table
// says so).
unsafe impl ZeroCopySend for Shm {
    unsafe fn type_name() -> &'static str {
        "ubrl::Transition/v1"
    }
}

// SAFETY: as above.
unsafe impl ZeroCopySend for Ack {
    unsafe fn type_name() -> &'static str {
        "ubrl::Ack/v2"
    }
}

fn ipc<E: std::fmt::Debug>(e: E) -> IngestError {
    IngestError::Ipc(format!("{e:?}"))
}

/// What the sink tells the receive loop after each batch.
pub enum Flow {
    /// Keep receiving.
    Continue,
    /// Stop receiving for now (for example the rate limiter refuses inserts); the loop sleeps briefly
    /// and asks again, leaving the rest in the queue so publishers feel the backpressure.
    Pause,
}

/// Counters of the receive loop.
#[derive(Clone, Copy, Debug, Default)]
pub struct IpcStats {
    pub samples: u64,
    pub dead_nodes_cleaned: u64,
}

/// At most this many received batches are held (copied out of shared memory) while the rate limiter
/// holds inserts back; beyond it the service stops receiving and publishers block as before.
const HOLD_SAMPLES: usize = 1024;

/// What the receive loop hands its batches to (the replay service's state, or a test's).
pub trait Sink {
    /// The subscriber exists: publishers can connect from now on. Called once.
    fn ready(&mut self);
    /// Asked before each receive: may more be taken now?
    fn can_take(&mut self) -> Flow;
    /// Every received batch, in order.
    fn ingest(&mut self, batch: &[Transition]);
    /// The acknowledgements to publish after each drain; all of them when `all` (the periodic
    /// tick, so a publisher that missed one gets it again).
    fn acks(&mut self, all: bool) -> Vec<Ack>;
    /// About every 100 ms, with the loop's counters.
    fn tick(&mut self, stats: &IpcStats);
}

type PubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;

/// The service side's iceoryx2 ports: the data subscriber, the wake-up listener and the
/// acknowledgement publisher (the node and services live as long as they do).
struct Ports {
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, [Shm], ()>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    acks: iceoryx2::port::publisher::Publisher<ipc::Service, [Ack], ()>,
    _services: (
        PubSub<[Shm]>,
        iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
        PubSub<[Ack]>,
    ),
    _node: Node<ipc::Service>,
}

impl Ports {
    /// Open (or create) the data, wake-up and acknowledgement services under `base`.
    fn open(base: &str, sizing: ServiceSizing) -> Result<Ports, IngestError> {
        let (data, wake, ack_name) = service_names(base)?;
        let node = NodeBuilder::new()
            .name(&NodeName::new("ubrl-replay").map_err(ipc)?)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ipc)?;
        let service = node
            .service_builder(&data)
            .publish_subscribe::<[Shm]>()
            .enable_safe_overflow(false)
            .max_publishers(sizing.max_publishers)
            .max_subscribers(4)
            .max_nodes(sizing.max_publishers + 8)
            .subscriber_max_buffer_size(sizing.subscriber_buffer)
            .history_size(0)
            .open_or_create()
            .map_err(ipc)?;
        let event = node
            .service_builder(&wake)
            .event()
            .max_notifiers(sizing.max_publishers)
            .max_listeners(4)
            .max_nodes(sizing.max_publishers + 8)
            .open_or_create()
            .map_err(ipc)?;
        // Acknowledgements: latest value wins, so safe overflow is on and a slow actor never blocks us.
        let ack_service = node
            .service_builder(&ack_name)
            .publish_subscribe::<[Ack]>()
            .enable_safe_overflow(true)
            .max_publishers(2)
            .max_subscribers(sizing.max_publishers + 4)
            .max_nodes(sizing.max_publishers + 8)
            .subscriber_max_buffer_size(ACK_BUFFER)
            .history_size(0)
            .open_or_create()
            .map_err(ipc)?;
        let acks = ack_service
            .publisher_builder()
            .initial_max_slice_len(sizing.max_publishers * 4)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(sizing.subscriber_buffer)
            .create()
            .map_err(ipc)?;
        let listener = event.listener_builder().create().map_err(ipc)?;
        Ok(Ports {
            subscriber,
            listener,
            acks,
            _services: (service, event, ack_service),
            _node: node,
        })
    }

    fn send_acks(&self, list: Vec<Ack>) -> Result<(), IngestError> {
        if list.is_empty() {
            return Ok(());
        }
        let sample = self.acks.loan_slice_uninit(list.len()).map_err(ipc)?;
        sample.write_from_slice(&list).send().map_err(ipc)?;
        Ok(())
    }

    /// Take what is queued: held batches first (oldest first, as far as the rate limiter allows),
    /// then new ones, until the queue is empty or `HOLD_SAMPLES` are held.
    fn drain(
        &self,
        held: &mut VecDeque<Vec<Transition>>,
        sink: &mut impl Sink,
        stats: &mut IpcStats,
    ) -> Result<(), IngestError> {
        loop {
            while let Some(front) = held.front() {
                if let Flow::Pause = sink.can_take() {
                    break;
                }
                sink.ingest(front);
                held.pop_front();
            }
            if held.len() >= HOLD_SAMPLES {
                std::thread::sleep(Duration::from_millis(1));
                return Ok(());
            }
            let Some(sample) = self.subscriber.receive().map_err(ipc)? else {
                if !held.is_empty() {
                    std::thread::sleep(Duration::from_millis(1));
                }
                return Ok(());
            };
            stats.samples += 1;
            if held.is_empty() && matches!(sink.can_take(), Flow::Continue) {
                sink.ingest(transitions(&sample));
            } else {
                // The limiter holds inserts back. Keep receiving (and release the sample slot)
                // instead of leaving batches in the queue: the queue serves publishers in a fixed
                // order, so pausing there starved the later ones, whereas a FIFO of held batches
                // serves actors in the order they sent. The actors still wait: a held batch is
                // acknowledged only once it is ingested.
                held.push_back(transitions(&sample).to_vec());
            }
        }
    }
}

/// Run the receive loop until `stop` is set, handing everything to `sink`.
pub fn serve(
    base: &str,
    sizing: ServiceSizing,
    stop: &AtomicBool,
    sink: &mut impl Sink,
) -> Result<IpcStats, IngestError> {
    crate::ingest::quiet_iceoryx2_logs();
    let mut stats = IpcStats {
        dead_nodes_cleaned: clean_dead_nodes(),
        ..Default::default()
    };
    let ports = Ports::open(base, sizing)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc)?;
    let _wake_guard = waitset.attach_notification(&ports.listener).map_err(ipc)?;
    let _tick_guard = waitset.attach_interval(Duration::from_millis(2)).map_err(ipc)?;
    sink.ready();
    let mut held = VecDeque::new();
    let (mut last_tick, mut last_clean) = (Instant::now(), Instant::now());
    while !stop.load(Ordering::Relaxed) {
        waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::from_millis(50))
            .map_err(ipc)?;
        ports.listener.try_wait(|_| {}).map_err(ipc)?;
        ports.drain(&mut held, sink, &mut stats)?;
        let periodic = last_tick.elapsed() >= Duration::from_millis(100);
        ports.send_acks(sink.acks(periodic))?;
        if last_clean.elapsed() >= Duration::from_secs(1) {
            // Publishers that died leave their nodes behind; remove them so their slots free up.
            stats.dead_nodes_cleaned += clean_dead_nodes();
            last_clean = Instant::now();
        }
        if periodic {
            sink.tick(&stats);
            last_tick = Instant::now();
        }
    }
    // Received batches are never dropped at shutdown: the limiter paces training, it does not
    // decide what is kept.
    for b in held.drain(..) {
        sink.ingest(&b);
    }
    ports.send_acks(sink.acks(true))?;
    Ok(stats)
}
