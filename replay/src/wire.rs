//! Conversions between the record type and the columnar protobuf batch (`proto::replay::Transitions`).

use proto::replay::Transitions;
use replay_core::record::{Transition, OBS_MAX};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("obs_dim {0} exceeds the record's {OBS_MAX}")]
    ObsDim(u32),
    #[error("column {column} has {got} entries, expected {want}")]
    Column {
        column: &'static str,
        got: usize,
        want: usize,
    },
    #[error("column {column} entry {index} = {value} does not fit the record")]
    Range {
        column: &'static str,
        index: usize,
        value: u64,
    },
}

/// Columns of `ts` (all must share one `obs_dim`; the first one's is used).
pub fn to_columns(ts: &[Transition]) -> Transitions {
    let d = ts.first().map_or(0, |t| t.obs_dim as usize);
    let mut c = Transitions {
        obs_dim: d as u32,
        ..Default::default()
    };
    c.states.reserve(ts.len() * d);
    c.next_states.reserve(ts.len() * d);
    for t in ts {
        c.states.extend_from_slice(&t.state[..d]);
        c.next_states.extend_from_slice(&t.next_state[..d]);
        c.actions.push(t.action as u32);
        c.rewards.push(t.reward);
        c.dones.push(t.done != 0);
        c.next_baseline_actions.push(t.next_baseline_action as u32);
        c.masks.push(t.mask as u32);
        c.init_priorities.push(t.init_priority);
        c.actor_ids.push(t.actor_id);
        c.episode_ids.push(t.episode_id);
        c.steps.push(t.step);
        c.policy_versions.push(t.policy_version);
        c.seqs.push(t.seq);
        c.horizons.push(t.horizon as u32);
        c.incarnations.push(t.incarnation);
    }
    c
}

/// Records from columns. Structural problems (ragged columns, values that do not fit) are errors;
/// content (NaN, action ranges) is left to [`Transition::validate`].
pub fn from_columns(c: &Transitions) -> Result<Vec<Transition>, WireError> {
    let d = c.obs_dim as usize;
    if d > OBS_MAX {
        return Err(WireError::ObsDim(c.obs_dim));
    }
    let n = c.actions.len();
    let check = |column: &'static str, got: usize, want: usize| {
        if got == want {
            Ok(())
        } else {
            Err(WireError::Column { column, got, want })
        }
    };
    check("states", c.states.len(), n * d)?;
    check("next_states", c.next_states.len(), n * d)?;
    check("rewards", c.rewards.len(), n)?;
    check("dones", c.dones.len(), n)?;
    check("next_baseline_actions", c.next_baseline_actions.len(), n)?;
    check("masks", c.masks.len(), n)?;
    check("init_priorities", c.init_priorities.len(), n)?;
    check("actor_ids", c.actor_ids.len(), n)?;
    check("episode_ids", c.episode_ids.len(), n)?;
    check("steps", c.steps.len(), n)?;
    check("policy_versions", c.policy_versions.len(), n)?;
    check("seqs", c.seqs.len(), n)?;
    // An empty column is a sender from before n-step returns: every record one-step.
    if !c.horizons.is_empty() {
        check("horizons", c.horizons.len(), n)?;
    }
    // An empty column is a sender from before incarnations travelled over gRPC.
    if !c.incarnations.is_empty() {
        check("incarnations", c.incarnations.len(), n)?;
    }
    let fit = |column: &'static str, index: usize, value: u32, max: u32| {
        if value <= max {
            Ok(())
        } else {
            Err(WireError::Range {
                column,
                index,
                value: value as u64,
            })
        }
    };
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        fit("actions", i, c.actions[i], u8::MAX as u32)?;
        fit("next_baseline_actions", i, c.next_baseline_actions[i], u8::MAX as u32)?;
        fit("masks", i, c.masks[i], u16::MAX as u32)?;
        let horizon = c.horizons.get(i).copied().unwrap_or(1);
        fit("horizons", i, horizon, u8::MAX as u32)?;
        let mut t = Transition::from_parts(&c.states[i * d..(i + 1) * d], &c.next_states[i * d..(i + 1) * d]);
        t.action = c.actions[i] as u8;
        t.reward = c.rewards[i];
        t.done = c.dones[i] as u8;
        t.next_baseline_action = c.next_baseline_actions[i] as u8;
        t.mask = c.masks[i] as u16;
        t.init_priority = c.init_priorities[i];
        t.actor_id = c.actor_ids[i];
        t.episode_id = c.episode_ids[i];
        t.step = c.steps[i];
        t.policy_version = c.policy_versions[i];
        t.seq = c.seqs[i];
        t.horizon = horizon as u8;
        t.incarnation = c.incarnations.get(i).copied().unwrap_or(0);
        out.push(t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_ragged_columns() {
        let ts: Vec<Transition> = (0..3)
            .map(|i| {
                let s = [i as f32; 16];
                let mut t = Transition::from_parts(&s, &s);
                t.action = i as u8;
                t.mask = 0x3ff;
                t.seq = 10 + i;
                t.horizon = 1 + i as u8;
                t
            })
            .collect();
        let c = to_columns(&ts);
        assert_eq!(from_columns(&c).unwrap(), ts);
        // A sender without the horizons column sends one-step records.
        let mut old = c.clone();
        old.horizons.clear();
        assert!(from_columns(&old).unwrap().iter().all(|t| t.horizon() == 1));
        let mut bad = c.clone();
        bad.horizons[2] = 256;
        assert!(matches!(
            from_columns(&bad),
            Err(WireError::Range { column: "horizons", .. })
        ));
        let mut bad = c.clone();
        bad.rewards.pop();
        assert_eq!(
            from_columns(&bad).unwrap_err(),
            WireError::Column {
                column: "rewards",
                got: 2,
                want: 3
            }
        );
        let mut bad = c.clone();
        bad.actions[1] = 300;
        assert!(matches!(
            from_columns(&bad),
            Err(WireError::Range { column: "actions", .. })
        ));
        let mut bad = c;
        bad.obs_dim = 40;
        assert_eq!(from_columns(&bad).unwrap_err(), WireError::ObsDim(40));
    }
}
