//! The learner's wire format for weights: what a `Weights` message carries (the online heads, the
//! count table, the run's configs) and how the actor turns one back into a model. The counterpart
//! of `replay::wire` for the learner's stream.
//!
//! **API boundary**: the learner encodes with [`message`], actors decode with [`decode`]; nothing
//! else reads `Weights.ensemble` or `Weights.counts`.

use algo::config::RunConfig;
use algo::counts::TrainCounts;
use algo::net::{Ensemble, Parts};
use algo::rollout::Model;
use algo::train::{Learner, TrainError};
use proto::learner::Weights;
use sim::Config;

/// The configs actors receive (as JSON) with every weight message.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct RunConfigs {
    pub run: RunConfig,
    pub scenario: Config,
}

impl RunConfigs {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("configs serialise")
    }
}

/// The learner's current online weights and counts as one stream message. `incarnation` tells a
/// restarted learner's versions (which restart at its stage's update count) from its predecessor's.
pub fn message(
    learner: &Learner,
    incarnation: u64,
    frames: u64,
    config_json: &str,
    stop: bool,
) -> Result<Weights, TrainError> {
    Ok(Weights {
        incarnation,
        version: learner.net.updates,
        ensemble: learner.net.online_to_bytes()?.into(),
        counts: learner.counts.to_bytes().into(),
        stop,
        frames,
        config_json: config_json.to_string(),
    })
}

/// Decode a weight message into a model (the actor side); refuses what the learner could not have sent.
pub fn decode(w: &Weights, run: &RunConfig, sc: &Config) -> Result<Model, String> {
    let net = Ensemble::from_bytes(run.net_config(sc), run.train, w.version, &w.ensemble, Parts::Online)
        .map_err(|e| format!("weights version {}: {e}", w.version))?;
    let counts = TrainCounts::from_bytes(&w.counts).map_err(|e| format!("counts version {}: {e}", w.version))?;
    Ok(Model {
        net,
        counts,
        version: w.version,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (RunConfig, Config, Learner) {
        let sc = Config::default();
        let run = RunConfig::default();
        let learner = Learner::new(
            Ensemble::new(run.net_config(&sc), run.train, 3).unwrap(),
            TrainCounts::new(run.counts, sc.obs_dim()).unwrap(),
        );
        (run, sc, learner)
    }

    #[test]
    fn a_message_decodes_to_the_same_heads() {
        let (run, sc, learner) = setup();
        let json = RunConfigs {
            run: run.clone(),
            scenario: sc.clone(),
        }
        .to_json();
        let w = message(&learner, 7, 100, &json, false).unwrap();
        let back: RunConfigs = serde_json::from_str(&w.config_json).unwrap();
        assert_eq!(back.run, run);
        let m = decode(&w, &back.run, &back.scenario).unwrap();
        let obs = vec![0.5f32; sc.obs_dim()];
        assert_eq!(m.net.q(&obs).unwrap(), learner.net.q(&obs).unwrap());
        assert_eq!(m.version, learner.net.updates);
    }

    /// After training (version > 0, weights moved off their initial values, counts filled), the
    /// message still decodes to the very same heads and counts: every layer and the count table
    /// travel, not just an initial network that any seed would rebuild.
    #[test]
    fn a_trained_network_decodes_to_the_same_heads_and_counts() {
        let (run, sc, mut learner) = setup();
        let before = learner.net.q(&vec![0.5f32; sc.obs_dim()]).unwrap();
        let batch: Vec<_> = (0..run.batch_size as u64)
            .map(|i| replay_core::synth::transition(1, i, sc.obs_dim()))
            .collect();
        let keys: Vec<u64> = (0..batch.len() as u64).collect();
        for _ in 0..5 {
            learner.update(&batch, &keys, &vec![1.0; batch.len()]).unwrap();
        }
        assert_eq!(learner.net.updates, 5);
        let w = message(&learner, 9, 640, "{}", false).unwrap();
        assert_eq!((w.version, w.incarnation, w.frames), (5, 9, 640));
        let m = decode(&w, &run, &sc).unwrap();
        assert_eq!(m.version, 5);
        for t in batch.iter().take(8) {
            let q = m.net.q(&t.state[..sc.obs_dim()]).unwrap();
            assert_eq!(q, learner.net.q(&t.state[..sc.obs_dim()]).unwrap());
            for a in 0..run.net_config(&sc).n_actions {
                assert_eq!(
                    m.counts.count(&t.state[..sc.obs_dim()], a),
                    learner.counts.count(&t.state[..sc.obs_dim()], a)
                );
            }
        }
        assert_ne!(
            m.net.q(&vec![0.5f32; sc.obs_dim()]).unwrap(),
            before,
            "training moved the weights"
        );
        assert!(m.counts.total() > 0);
    }

    #[test]
    fn truncated_weights_or_counts_are_refused() {
        let (run, sc, learner) = setup();
        let mut w = message(&learner, 1, 0, "{}", false).unwrap();
        let full = w.ensemble.clone();
        w.ensemble.truncate(full.len() / 2);
        assert!(decode(&w, &run, &sc).err().unwrap().contains("weights version"));
        w.ensemble = full;
        w.counts.truncate(3);
        assert!(decode(&w, &run, &sc).err().unwrap().contains("counts version"));
    }
}
