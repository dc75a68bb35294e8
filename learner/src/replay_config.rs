//! The replay service's settings a run needs, as the service's own config type (so the two cannot
//! drift apart the way a hand-written TOML string could).

use algo::config::RunConfig;
use replay::service::ServeConfig;
use sim::Config;

/// Capacity, α and heads from the run, the scenario's shapes, and a samples-per-insert limit of
/// `replay_ratio × batch_size` with about 1,000 frames of slack (so actors cannot outrun the learner
/// by more, yet neither side waits on the other's round trips, as it did with 64), and a short
/// shared-memory queue (8 samples per actor) so a held-back push blocks the actor instead of piling
/// up stale transitions. Addresses, tokens and paths stay the service's defaults: its flags set them.
pub fn replay_config(run: &RunConfig, sc: &Config) -> ServeConfig {
    let spi = run.replay_ratio * run.batch_size as f64;
    let max_batch = (run.batch_size * 4).max(64);
    ServeConfig {
        capacity: run.capacity,
        alpha: run.alpha,
        samples_per_insert: spi,
        min_size_to_sample: run.learning_starts.max(run.batch_size as u64),
        error_buffer: spi.max(1.0) + max_batch as f64 + 1000.0 * spi.max(1.0),
        max_sample_batch: max_batch,
        subscriber_buffer: 8,
        obs_dim: sc.obs_dim(),
        n_actions: sc.n_actions(),
        n_heads: run.heads,
        seed: run.seed,
        ..ServeConfig::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_config_is_valid_and_survives_its_toml() {
        let run = RunConfig {
            replay_ratio: 0.25,
            batch_size: 32,
            capacity: 5000,
            ..RunConfig::default()
        };
        let cfg = replay_config(&run, &Config::default());
        cfg.validate().unwrap();
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(toml::from_str::<ServeConfig>(&text).unwrap(), cfg);
        assert_eq!(cfg.samples_per_insert, 8.0);
        assert_eq!(cfg.capacity, 5000);
    }
}
