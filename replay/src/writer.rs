//! The actors' writer (Acme's adder, Reverb's writer): one handle over both ways into the replay
//! service, iceoryx2 shared memory on its machine and the gRPC `Push` stream from elsewhere, that
//! delivers transitions in bounded pushes, retries through a service restart and reports what it
//! could not deliver. It lives beside the service so the two sides of the protocol change together.

use crate::client::GrpcPusher;
use crate::ingest::{IngestConfig, Publisher};
use proto::rpc::Link;
use replay_core::Transition;
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum WriterError {
    #[error("cannot deliver transitions to the replay service for {secs:.0} s: {last}")]
    Gone { secs: f64, last: String },
}

/// How transitions reach the replay service.
#[derive(Clone, Debug)]
pub enum Transport {
    /// iceoryx2 shared memory (the replay service runs on this machine).
    Ipc { service: String },
    /// The gRPC `Push` stream (another machine).
    Grpc { addr: String },
}

/// Where and how a writer delivers.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// The actor id stamped on every transition.
    pub id: u32,
    pub transport: Transport,
    /// Token and TLS for the gRPC transport.
    pub link: Link,
    /// Transitions per push at most.
    pub batch: usize,
    /// Keep retrying a push (or the connection) this long before giving up.
    pub timeout: Duration,
    /// The run's frame budget, once known. A gRPC writer whose pushes are refused asks the service
    /// how much it holds: at the budget the run's data is collected and the writer stops retrying,
    /// whatever the learner's weight stream said (an actor whose stream stalled never heard its
    /// `stop` and retried until it gave up with an error).
    pub budget: Option<u64>,
}

enum Sink {
    Ipc(Box<Publisher>),
    Grpc(Box<GrpcPusher>),
}

/// A connected writer.
pub struct Writer {
    opts: WriterOptions,
    sink: Sink,
    budget_collected: bool,
}

impl Writer {
    /// Connect, retrying for up to `opts.timeout` (the service may still be starting).
    pub fn connect(opts: &WriterOptions) -> Result<Writer, WriterError> {
        Ok(Writer {
            sink: connect_sink(opts)?,
            opts: opts.clone(),
            budget_collected: false,
        })
    }

    /// The service was found holding the run's whole budget (see [`WriterOptions::budget`]).
    pub fn budget_collected(&self) -> bool {
        self.budget_collected
    }

    /// Ask a gRPC service whether it holds the run's budget (remembered once true).
    fn check_budget(&mut self) -> bool {
        if let (Sink::Grpc(p), Some(b), false) = (&mut self.sink, self.opts.budget, self.budget_collected) {
            self.budget_collected = p.inserted().is_ok_and(|n| n >= b);
            if self.budget_collected {
                tracing::info!("the replay service holds the run's {b} frames: the run's data is collected");
            }
        }
        self.budget_collected
    }

    /// This start's stream id, stamped on every transition (a restarted actor is a new stream).
    pub fn incarnation(&self) -> u32 {
        match &self.sink {
            Sink::Ipc(p) => p.incarnation(),
            Sink::Grpc(p) => p.incarnation(),
        }
    }

    /// Transitions pushed so far (the next sequence number), delivered or still queued.
    pub fn pushed(&self) -> u64 {
        match &self.sink {
            Sink::Ipc(p) => p.next_seq(),
            Sink::Grpc(p) => p.next_seq(),
        }
    }

    /// Transitions sent again to a restarted service.
    pub fn resent(&self) -> u64 {
        match &self.sink {
            Sink::Ipc(p) => p.resent,
            Sink::Grpc(p) => p.resent,
        }
    }

    /// The service is there (a failed push was backpressure, not absence).
    pub fn present(&self) -> bool {
        match &self.sink {
            Sink::Ipc(p) => p.service_present(),
            Sink::Grpc(_) => true,
        }
    }

    /// Pushed but not yet taken by the service (shared memory only; a gRPC push returns taken).
    pub fn unacked(&mut self) -> u64 {
        match &mut self.sink {
            Sink::Ipc(p) => p.unacked(),
            Sink::Grpc(_) => 0,
        }
    }

    /// Wait up to `timeout` for the service to take everything pushed.
    pub fn flush(&mut self, timeout: Duration) -> Result<(), String> {
        match &mut self.sink {
            Sink::Ipc(p) => p.flush(timeout).map_err(|e| e.to_string()),
            Sink::Grpc(_) => Ok(()),
        }
    }

    fn push(&mut self, ts: &[Transition]) -> Result<(), String> {
        match &mut self.sink {
            Sink::Ipc(p) => p.push_batch(ts).map_err(|e| e.to_string()),
            Sink::Grpc(p) => p.push_batch(ts).map(|_| ()).map_err(|e| e.to_string()),
        }
    }

    /// Deliver `pending` in pushes of at most `batch` records (and the publisher's `max_batch`):
    /// an episode's end adds its whole n-step window at once, which can take `pending` past one
    /// push. Delivered records leave `pending`; returns `false`, leaving the undelivered rest, when
    /// `abandon()` turned true while retrying (the run ended).
    pub fn deliver_all(
        &mut self,
        pending: &mut Vec<Transition>,
        abandon: impl Fn() -> bool,
    ) -> Result<bool, WriterError> {
        let chunk = self.opts.batch.min(IngestConfig::default().max_batch).max(1);
        while !pending.is_empty() {
            let n = pending.len().min(chunk);
            if !self.deliver(&pending[..n], &abandon)? {
                return Ok(false);
            }
            pending.drain(..n);
        }
        Ok(true)
    }

    /// Push with retries for up to `timeout` (the publisher itself waits boundedly): a replay
    /// restart costs a pause, not data; only a service gone for good is an error.
    fn deliver(&mut self, ts: &[Transition], abandon: impl Fn() -> bool) -> Result<bool, WriterError> {
        let grpc = matches!(self.opts.transport, Transport::Grpc { .. });
        if ts.is_empty() {
            return Ok(true);
        }
        let t0 = Instant::now();
        loop {
            match self.push(ts) {
                Ok(()) => return Ok(true),
                Err(_) if abandon() || self.check_budget() => return Ok(false),
                // Held back by a service that is there (the learner is behind or restarting): keep
                // waiting; only a service that is gone for `timeout` is an error.
                Err(_) if self.present() && !grpc => std::thread::sleep(Duration::from_millis(10)),
                Err(last) if t0.elapsed() > self.opts.timeout => {
                    return Err(WriterError::Gone {
                        secs: self.opts.timeout.as_secs_f64(),
                        last,
                    })
                }
                Err(e) => {
                    tracing::warn!("push failed ({e}); retrying");
                    std::thread::sleep(Duration::from_millis(200));
                    // A new connection, the same stream: a new incarnation would orphan what
                    // the old one had pushed but the service had not yet made durable.
                    if let Sink::Grpc(p) = &mut self.sink {
                        let _ = p.reconnect();
                    }
                }
            }
        }
    }

    /// Deliver what is left at the end and flush shared memory. Once the run's budget is reached
    /// (`budget_done`) the service's rate limit no longer takes data, so a short flush reports the
    /// remainder rather than hiding it. Returns the transitions not taken.
    pub fn finish(
        &mut self,
        pending: &mut Vec<Transition>,
        budget_done: impl Fn() -> bool,
    ) -> Result<u64, WriterError> {
        self.deliver_all(pending, &budget_done)?;
        let done = budget_done() || self.budget_collected;
        let mut undelivered = pending.len() as u64;
        let flush_wait = if done { 0.5 } else { 5.0 };
        if let Err(e) = self.flush(Duration::from_secs_f64(flush_wait)) {
            if !done {
                return Err(WriterError::Gone {
                    secs: flush_wait,
                    last: e,
                });
            }
            undelivered += self.unacked();
        }
        Ok(undelivered)
    }
}

fn connect_sink(opts: &WriterOptions) -> Result<Sink, WriterError> {
    let t0 = Instant::now();
    loop {
        let r = match &opts.transport {
            Transport::Ipc { service } => Publisher::connect(
                IngestConfig {
                    service: service.clone(),
                    ..Default::default()
                },
                opts.id,
            )
            .map(|p| Sink::Ipc(Box::new(p)))
            .map_err(|e| e.to_string()),
            Transport::Grpc { addr } => GrpcPusher::connect_with(addr, &opts.link, opts.id)
                .map(|p| Sink::Grpc(Box::new(p)))
                .map_err(|e| e.to_string()),
        };
        match r {
            Ok(s) => return Ok(s),
            Err(last) if t0.elapsed() > opts.timeout => {
                return Err(WriterError::Gone {
                    secs: opts.timeout.as_secs_f64(),
                    last,
                })
            }
            Err(_) => std::thread::sleep(Duration::from_millis(200)),
        }
    }
}
