//! The replay service's Prometheus metrics (`replay serve --metrics ADDR`): totals and gauges read
//! from the service's state at every scrape (limiter waits included), plus call latencies recorded
//! where they happen. The only module of `replay` that names a metric.
//!
//! Names: `ubrl_replay_received_total{transport}` (ipc, grpc), `ubrl_replay_inserted_total`,
//! `ubrl_replay_rejected_total{reason}`, `ubrl_replay_lost_total`, `ubrl_replay_duplicates_total`,
//! `ubrl_replay_sampled_total` (items), `ubrl_replay_priority_updates_total`,
//! `ubrl_replay_evicted_total`, `ubrl_replay_buffer_size`, `ubrl_replay_buffer_capacity`,
//! `ubrl_replay_actor_next_seq{actor}`, `ubrl_replay_actor_last_message_age_seconds{actor}`,
//! `ubrl_replay_refused_calls_total{reason}`, `ubrl_replay_refused_total{code}`,
//! `ubrl_replay_snapshots_written_total`, `ubrl_replay_limiter_insert_holds_total` (times the
//! samples-per-insert limit held a batch back), `ubrl_replay_limiter_sample_waits_total` (Sample
//! calls that had to wait), `ubrl_replay_sample_seconds` and
//! `ubrl_replay_update_priorities_seconds` (histograms).

use super::Shared;
use std::time::Duration;

/// What a scrape reads first.
pub fn refresh(shared: Shared) -> telemetry::Refresh {
    std::sync::Arc::new(move || {
        let (s, actors, waits) = {
            let st = shared.lock().unwrap();
            (st.stats_reply(), st.actors_last_seen(), st.limiter_waits)
        };
        metrics::counter!("ubrl_replay_received_total", "transport" => "ipc").absolute(s.received_ipc);
        metrics::counter!("ubrl_replay_received_total", "transport" => "grpc").absolute(s.received_grpc);
        metrics::counter!("ubrl_replay_inserted_total").absolute(s.inserted);
        for (reason, n) in &s.rejected {
            metrics::counter!("ubrl_replay_rejected_total", "reason" => reason.clone()).absolute(*n);
        }
        metrics::counter!("ubrl_replay_lost_total").absolute(s.lost);
        metrics::counter!("ubrl_replay_duplicates_total").absolute(s.duplicates);
        metrics::counter!("ubrl_replay_sampled_total").absolute(s.sampled);
        metrics::counter!("ubrl_replay_priority_updates_total").absolute(s.priority_updates);
        metrics::counter!("ubrl_replay_evicted_total").absolute(s.evicted);
        metrics::counter!("ubrl_replay_snapshots_written_total").absolute(s.snapshots_written);
        metrics::gauge!("ubrl_replay_buffer_size").set(s.size as f64);
        metrics::gauge!("ubrl_replay_buffer_capacity").set(s.capacity as f64);
        for (reason, n) in &s.refused_calls {
            metrics::counter!("ubrl_replay_refused_calls_total", "reason" => reason.clone()).absolute(*n);
        }
        for (code, n) in &s.refused_by_code {
            metrics::counter!("ubrl_replay_refused_total", "code" => code.clone()).absolute(*n);
        }
        metrics::counter!("ubrl_replay_limiter_insert_holds_total").absolute(waits.0);
        metrics::counter!("ubrl_replay_limiter_sample_waits_total").absolute(waits.1);
        for (id, next_seq, age) in actors {
            let actor = id.to_string();
            metrics::gauge!("ubrl_replay_actor_next_seq", "actor" => actor.clone()).set(next_seq as f64);
            metrics::gauge!("ubrl_replay_actor_last_message_age_seconds", "actor" => actor).set(age.as_secs_f64());
        }
    })
}

pub fn sample_took(d: Duration) {
    metrics::histogram!("ubrl_replay_sample_seconds").record(d.as_secs_f64());
}

pub fn update_priorities_took(d: Duration) {
    metrics::histogram!("ubrl_replay_update_priorities_seconds").record(d.as_secs_f64());
}
