//! `eval q`: one stage's ten heads' Q-values, their mean and variance, and N_t for every action at
//! one observation given by hand (debugging a policy without writing code).

use algo::qtable::mean_var;
use algo::ubrl::drl_action;
use anyhow::{bail, Result};
use serde::Serialize;
use std::path::Path;

#[derive(Clone, Debug, Serialize)]
pub struct QDump {
    pub stage: String,
    pub frames: u64,
    pub obs: Vec<f32>,
    /// `heads[e][a]`: head e's Q of action a.
    pub heads: Vec<Vec<f32>>,
    pub mean: Vec<f32>,
    /// Variance across heads (population), per action.
    pub variance: Vec<f32>,
    /// Training count N_t(s, a) per action.
    pub n_t: Vec<u32>,
    /// The action with the largest mean Q (DRL's choice).
    pub greedy: usize,
}

/// The heads at `obs` for the stage in `dir`; `obs` must have the stage's observation length.
pub fn q_at(dir: &Path, obs: &[f32]) -> Result<QDump> {
    let (name, st) = crate::load_stage(dir)?;
    let want = st.meta.scenario.obs_dim();
    if obs.len() != want {
        bail!("--obs has {} numbers; this stage's observation has {want}", obs.len());
    }
    if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
        bail!("--obs number {i} is not finite ({})", obs[i]);
    }
    let heads = st.net.q(obs)?;
    let n_act = heads.first().map_or(0, Vec::len);
    let (mean, variance): (Vec<f32>, Vec<f32>) = (0..n_act).map(|a| mean_var(&heads, a)).unzip();
    let n_t = (0..n_act).map(|a| st.counts.count(obs, a)).collect();
    // DRL's choice, ties to the lower index as DRL breaks them.
    let greedy = drl_action(&heads);
    Ok(QDump {
        stage: name,
        frames: st.meta.frames,
        obs: obs.to_vec(),
        heads,
        mean,
        variance,
        n_t,
        greedy,
    })
}

impl QDump {
    pub fn render(&self) -> String {
        let mut s = format!(
            "stage {} ({} frames)\naction   mean Q   variance      N_t\n",
            self.stage, self.frames
        );
        for a in 0..self.mean.len() {
            s += &format!(
                "{a:>6} {:>8.4} {:>10.6} {:>8}{}\n",
                self.mean[a],
                self.variance[a],
                self.n_t[a],
                if a == self.greedy { "  <- greedy" } else { "" }
            );
        }
        s
    }
}
