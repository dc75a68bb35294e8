//! The temporal-difference maths of one update, pure and unit-tested alone: the per-transition
//! discount γ^n, the target (baseline, Double DQN or count-bounded next action, clipped to the Q
//! bounds), each head's Huber loss and its gradient with respect to Q(s, a), and the priorities
//! the replay receives. `net::Ensemble::step` runs the networks and calls these.

use crate::net::{TargetMode, TrainBatch};

/// Huber loss with δ = 1.
pub fn huber(td: f32) -> f32 {
    let a = td.abs();
    if a <= 1.0 {
        0.5 * td * td
    } else {
        a - 0.5
    }
}

/// d huber / d td.
pub fn huber_grad(td: f32) -> f32 {
    td.clamp(-1.0, 1.0)
}

/// The first index of the largest value.
pub fn argmax(v: &[f32]) -> usize {
    (0..v.len()).fold(0, |b, a| if v[a] > v[b] { a } else { b })
}

/// The argmax over the actions whose bit is set in `allowed` (ties to the lower index), if any.
pub fn argmax_allowed(v: &[f32], allowed: u16) -> Option<usize> {
    (0..v.len())
        .filter(|&a| allowed >> a & 1 == 1)
        .fold(None, |b: Option<usize>, a| match b {
            Some(b) if v[b] >= v[a] => Some(b),
            _ => Some(a),
        })
}

/// γ^n for each transition's bootstrap (`horizons` empty: every transition one-step).
pub fn discounts(gamma: f32, horizons: &[u32], n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| gamma.powi(horizons.get(i).map_or(1, |&h| h.max(1)) as i32))
        .collect()
}

/// One head's Q-values on a batch, row-major `[transition, action]`.
pub struct HeadQ<'a> {
    /// Online Q at the states.
    pub q: &'a [f32],
    /// Target Q at the next states.
    pub target_next: &'a [f32],
    /// Online Q at the next states (Double and Bounded modes pick the next action with it).
    pub online_next: Option<&'a [f32]>,
}

/// What one head learns from a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadLoss {
    /// Q(s, a) − y for every transition (masked or not: priorities use them).
    pub tds: Vec<f32>,
    /// The importance-weighted Huber loss, a mean over the transitions this head's mask selects.
    pub loss: f32,
    /// d loss / d Q, row-major like the Q-values (non-zero only at the taken, masked actions).
    pub grad: Vec<f32>,
}

/// Head `e`'s TD errors, loss and gradient. Each head's loss is the mean over its own bootstrap
/// subset, so its gradient scale does not shrink with the number of heads (with a sum over all
/// heads' samples the gradients fell below Adam's ε = 1e-4 and learning stalled).
pub fn head_loss(
    e: usize,
    n_actions: usize,
    mode: TargetMode,
    q_bounds: [f32; 2],
    discounts: &[f32],
    batch: &TrainBatch,
    hq: &HeadQ,
) -> HeadLoss {
    let (a_n, bsz) = (n_actions, batch.len());
    let [q_lo, q_hi] = q_bounds;
    let n_e = (batch.masks.iter().filter(|&&m| m >> e & 1 == 1).count() as f32).max(1.0);
    let mut grad = vec![0f32; bsz * a_n];
    let mut tds = Vec::with_capacity(bsz);
    let mut loss = 0f32;
    for i in 0..bsz {
        let row = i * a_n..(i + 1) * a_n;
        let a_next = match (hq.online_next, mode) {
            (Some(qo), TargetMode::Bounded) => {
                argmax_allowed(&qo[row], batch.next_allowed[i]).unwrap_or(batch.next_baseline_actions[i] as usize)
            }
            (Some(qo), _) => argmax(&qo[row]),
            (None, _) => batch.next_baseline_actions[i] as usize,
        };
        let not_done = if batch.dones[i] { 0.0 } else { 1.0 };
        let y = (batch.rewards[i] + discounts[i] * not_done * hq.target_next[i * a_n + a_next]).clamp(q_lo, q_hi);
        let a = batch.actions[i] as usize;
        let td = hq.q[i * a_n + a] - y;
        tds.push(td);
        if batch.masks[i] >> e & 1 == 1 {
            let w = batch.weights[i];
            loss += w * huber(td) / n_e;
            grad[i * a_n + a] = w * huber_grad(td) / n_e;
        }
    }
    HeadLoss { tds, loss, grad }
}

/// Each transition's new priority: the mean |TD| over the heads its mask selects (over all heads
/// when it selects none), + 1e-6. The heads' |TD|, not |mean signed TD|: errors of opposite sign
/// cancelled, and priorities fell to the 1e-6 floor while every head was still wrong.
pub fn priorities(tds: &[&[f32]], masks: &[u16]) -> Vec<f32> {
    (0..masks.len())
        .map(|i| {
            let (mut s, mut k, mut all) = (0f32, 0f32, 0f32);
            for (e, t) in tds.iter().enumerate() {
                all += t[i].abs();
                if masks[i] >> e & 1 == 1 {
                    s += t[i].abs();
                    k += 1.0;
                }
            }
            (if k > 0.0 { s / k } else { all / tds.len() as f32 }) + 1e-6
        })
        .collect()
}

/// Mean of `q[head][i]` over heads and rows, and the mean over rows of the variance across heads
/// (population variance, as the UBRL rule's σ²).
pub fn mean_and_head_variance(q: &[&[f32]]) -> (f32, f32) {
    let (e, n) = (q.len(), q.first().map_or(0, |h| h.len()));
    if e == 0 || n == 0 {
        return (0.0, 0.0);
    }
    let (mut sum, mut var) = (0f64, 0f64);
    for i in 0..n {
        let m = q.iter().map(|h| h[i] as f64).sum::<f64>() / e as f64;
        sum += m;
        var += q.iter().map(|h| (h[i] as f64 - m).powi(2)).sum::<f64>() / e as f64;
    }
    ((sum / n as f64) as f32, (var / n as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two transitions, two actions: (s0, a1, r 0, not done, baseline next 0) and (s1, a0, r 1, done).
    fn batch(masks: [u16; 2]) -> TrainBatch {
        TrainBatch {
            states: vec![0.0; 2],
            next_states: vec![0.0; 2],
            actions: vec![1, 0],
            rewards: vec![0.0, 1.0],
            dones: vec![false, true],
            next_baseline_actions: vec![0, 1],
            horizons: Vec::new(),
            masks: masks.to_vec(),
            next_allowed: vec![0b10, 0b11],
            weights: vec![1.0, 0.5],
        }
    }

    const Q: [f32; 4] = [0.1, 0.4, 0.8, 0.3];
    const TARGET_NEXT: [f32; 4] = [0.5, 0.9, 0.2, 0.7];
    const ONLINE_NEXT: [f32; 4] = [0.6, 0.1, 0.0, 0.0];

    fn loss(mode: TargetMode, masks: [u16; 2], gamma: f32) -> HeadLoss {
        let b = batch(masks);
        let hq = HeadQ {
            q: &Q,
            target_next: &TARGET_NEXT,
            online_next: (mode != TargetMode::Baseline).then_some(&ONLINE_NEXT[..]),
        };
        head_loss(0, 2, mode, [0.0, 1.0], &discounts(gamma, &[], 2), &b, &hq)
    }

    #[test]
    fn each_mode_picks_its_next_action_and_a_terminal_bootstraps_nothing() {
        // Baseline: next action 0 → y = 0.9·0.5; Double: online argmax 0 → the same target value;
        // Bounded: only action 1 allowed → y = 0.9·0.9. The done transition: y = r = 1.
        let close = |a: f32, b: f32| (a - b).abs() < 1e-6;
        let base = loss(TargetMode::Baseline, [1, 1], 0.9);
        assert!(
            close(base.tds[0], 0.4 - 0.45) && close(base.tds[1], 0.8 - 1.0),
            "{base:?}"
        );
        assert_eq!(loss(TargetMode::Double, [1, 1], 0.9).tds, base.tds);
        let bounded = loss(TargetMode::Bounded, [1, 1], 0.9);
        assert!(close(bounded.tds[0], 0.4 - 0.81), "{bounded:?}");
    }

    #[test]
    fn targets_are_clipped_to_the_q_bounds() {
        let b = TrainBatch {
            rewards: vec![5.0, -5.0],
            dones: vec![true, true],
            ..batch([1, 1])
        };
        let hq = HeadQ {
            q: &Q,
            target_next: &TARGET_NEXT,
            online_next: None,
        };
        let l = head_loss(0, 2, TargetMode::Baseline, [0.0, 1.0], &[1.0, 1.0], &b, &hq);
        assert_eq!(l.tds, vec![0.4 - 1.0, 0.8 - 0.0]);
    }

    #[test]
    fn only_masked_transitions_carry_loss_and_gradient_weighted_and_averaged() {
        let l = loss(TargetMode::Baseline, [1, 0], 0.9);
        let td0 = l.tds[0];
        assert_eq!(l.grad, vec![0.0, huber_grad(td0), 0.0, 0.0]);
        assert!((l.loss - huber(td0)).abs() < 1e-7);
        // Both masked: the mean over two, the second weighted by 0.5.
        let both = loss(TargetMode::Baseline, [1, 1], 0.9);
        assert!((both.loss - (huber(td0) + 0.5 * huber(both.tds[1])) / 2.0).abs() < 1e-7);
        // Head 1's bit is set nowhere: no loss, no gradient.
        let b = batch([1, 1]);
        let hq = HeadQ {
            q: &Q,
            target_next: &TARGET_NEXT,
            online_next: None,
        };
        let h1 = head_loss(1, 2, TargetMode::Baseline, [0.0, 1.0], &[0.9, 0.9], &b, &hq);
        assert_eq!((h1.loss, h1.grad.iter().any(|&g| g != 0.0)), (0.0, false));
    }

    #[test]
    fn n_step_transitions_discount_by_gamma_to_the_n() {
        assert_eq!(discounts(0.5, &[], 2), vec![0.5, 0.5]);
        assert_eq!(discounts(0.5, &[3, 0], 2), vec![0.125, 0.5]);
    }

    #[test]
    fn huber_is_quadratic_inside_and_linear_outside() {
        assert_eq!((huber(0.5), huber_grad(0.5)), (0.125, 0.5));
        assert_eq!((huber(-3.0), huber_grad(-3.0)), (2.5, -1.0));
    }

    #[test]
    fn priorities_average_the_masked_heads_or_all_of_them() {
        let (h0, h1) = ([0.2f32, -0.4], [-0.6f32, 0.8]);
        let p = priorities(&[&h0, &h1], &[0b01, 0]);
        assert!((p[0] - (0.2 + 1e-6)).abs() < 1e-7, "{p:?}");
        assert!((p[1] - (0.6 + 1e-6)).abs() < 1e-7, "{p:?}");
    }

    #[test]
    fn mean_q_and_head_variance_follow_their_definitions() {
        let (a, b) = ([0.0f32, 1.0], [1.0f32, 1.0]);
        // Row 0: heads 0 and 1 → mean 0.5, variance 0.25; row 1: mean 1, variance 0.
        assert_eq!(mean_and_head_variance(&[&a, &b]), (0.75, 0.125));
        assert_eq!(mean_and_head_variance(&[]), (0.0, 0.0));
    }
}
