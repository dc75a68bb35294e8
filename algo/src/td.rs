//! The update's maths in one place, pure and unit-tested alone: the TD target by mode (baseline,
//! Double DQN, count-bounded, with the bounded target's allowed next actions), the batch a step
//! trains on, the per-transition discount γ^n, each head's Huber loss and its gradient with
//! respect to Q(s, a), and the priorities the replay receives. `net::Ensemble::step` runs the
//! networks and calls these; `train::Learner::update` assembles the batch.
//!
//! A new target is one [`TargetMode`] arm and its case in [`TargetMode::next_action`] (plus
//! [`TargetMode::uses_online_next`] / [`TargetMode::uses_allowed`] if it needs those inputs).

use crate::counts::TrainCounts;
use crate::qtable::{argmax, argmax_allowed, head_mean_var};
use replay_core::Transition;

/// How the TD target picks the next action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetMode {
    /// r + γ·Q'(s', π_rb(s')): the paper's Methods equation, with the stored next baseline action.
    Baseline,
    /// Double DQN: r + γ·Q'(s', argmax_a Q(s', a)), per head (the authors' code, the paper's case study).
    Double,
    /// Double DQN whose argmax ranges only over π_rb(s') and the actions trained at least
    /// `target_n_thres` times at s' (N_t, the paper's count estimator): the training-count bound of
    /// UBRL applied to the backup. An action never tried in a situation gets its Q from the network's
    /// extrapolation, and the max over those extrapolations is what ran plain Double DQN up to the
    /// clip (`eval calibrate`: mean Q 0.98 on baseline states whose mean return is 0.45).
    Bounded,
}

impl TargetMode {
    /// The target picks the next action with the online network at s' (that pass is then run).
    pub fn uses_online_next(self) -> bool {
        match self {
            TargetMode::Baseline => false,
            TargetMode::Double | TargetMode::Bounded => true,
        }
    }

    /// The target restricts the next action to [`allowed_next`]'s mask (the batch carries one).
    pub fn uses_allowed(self) -> bool {
        self == TargetMode::Bounded
    }

    /// The action at s' the target bootstraps from: `online_next` is the online Q-row at s' when
    /// [`uses_online_next`](Self::uses_online_next), `allowed` the mask when
    /// [`uses_allowed`](Self::uses_allowed), `baseline` π_rb(s').
    pub fn next_action(self, online_next: Option<&[f32]>, allowed: u16, baseline: usize) -> usize {
        match (self, online_next) {
            (TargetMode::Bounded, Some(qo)) => argmax_allowed(qo, allowed).unwrap_or(baseline),
            (TargetMode::Double, Some(qo)) => argmax(qo),
            _ => baseline,
        }
    }
}

/// The bounded target's candidates at s': π_rb(s') always, the other actions once trained at least
/// `n_min` times there (N_t, read into `scratch`). Bit a = action a.
pub fn allowed_next(
    counts: &TrainCounts,
    next_state: &[f32],
    baseline: u8,
    n_min: u32,
    n_actions: usize,
    scratch: &mut Vec<u32>,
) -> u16 {
    counts.count_actions(next_state, n_actions, scratch);
    (0..n_actions)
        .filter(|&a| scratch[a] >= n_min)
        .fold(1u16 << baseline, |m, a| m | 1 << a)
}

/// One batch for a training step, column by column (row-major states).
#[derive(Clone, Debug, Default)]
pub struct TrainBatch {
    pub states: Vec<f32>,
    pub next_states: Vec<f32>,
    pub actions: Vec<u8>,
    pub rewards: Vec<f32>,
    pub dones: Vec<bool>,
    pub next_baseline_actions: Vec<u8>,
    /// Decisions each transition spans (n-step returns): the bootstrap is discounted by γ^n. Empty
    /// means every transition is one-step.
    pub horizons: Vec<u32>,
    /// Bootstrap masks, bit e = head e learns from this transition.
    pub masks: Vec<u16>,
    /// `bounded` target only: bit a = action a may be the next action at s' (one per transition).
    pub next_allowed: Vec<u16>,
    /// Importance-sampling weights.
    pub weights: Vec<f32>,
}

impl TrainBatch {
    pub fn len(&self) -> usize {
        self.actions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Refill with `items` and their importance `weights` (`obs_dim` numbers of each state). A
    /// target that [`uses_allowed`](TargetMode::uses_allowed) gets each s′'s mask from `bound`
    /// (the counts and the threshold). Errors name a transition of the wrong shape.
    pub fn fill(
        &mut self,
        items: &[Transition],
        weights: &[f32],
        obs_dim: usize,
        n_actions: usize,
        bound: Option<(&TrainCounts, u32)>,
        scratch: &mut Vec<u32>,
    ) -> Result<(), String> {
        self.clear();
        for (t, &w) in items.iter().zip(weights) {
            if t.obs_dim as usize != obs_dim {
                return Err(format!(
                    "a sampled transition has {} observation numbers, the network expects {obs_dim}",
                    t.obs_dim
                ));
            }
            self.states.extend_from_slice(&t.state[..obs_dim]);
            self.next_states.extend_from_slice(&t.next_state[..obs_dim]);
            self.actions.push(t.action);
            self.rewards.push(t.reward);
            self.dones.push(t.done != 0);
            self.next_baseline_actions.push(t.next_baseline_action);
            self.horizons.push(t.horizon());
            self.masks.push(t.mask);
            self.weights.push(w);
            if let Some((counts, n_min)) = bound {
                let s1 = &t.next_state[..obs_dim];
                self.next_allowed.push(allowed_next(
                    counts,
                    s1,
                    t.next_baseline_action,
                    n_min,
                    n_actions,
                    scratch,
                ));
            }
        }
        Ok(())
    }

    fn clear(&mut self) {
        self.states.clear();
        self.next_states.clear();
        self.actions.clear();
        self.rewards.clear();
        self.dones.clear();
        self.next_baseline_actions.clear();
        self.horizons.clear();
        self.masks.clear();
        self.weights.clear();
        self.next_allowed.clear();
    }
}

/// The next states whose Q-values [`head_loss`] reads, by network: the target network's at every
/// transition that is not terminal, and the online network's (which picks the next action) only
/// where the pick can differ: not terminal and, for the bounded target, more than one action
/// allowed (with one, it is π_rb(s′) whatever the values). A backend may leave every other row of
/// [`HeadQ::target_next`] and [`HeadQ::online_next`] uncomputed: no result depends on it. In a
/// run, terminal records and next states where only π_rb(s′) has been trained often are a large
/// share of a batch (the learner's `next_rows` curves).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct NextRows {
    /// Rows the target network runs on.
    pub target: Vec<usize>,
    /// Rows the online network runs on at s′ (a subset of `target`).
    pub online: Vec<usize>,
}

/// The [`NextRows`] of `batch` under `mode`.
pub fn next_rows(mode: TargetMode, batch: &TrainBatch) -> NextRows {
    let target: Vec<usize> = (0..batch.len()).filter(|&i| !batch.dones[i]).collect();
    let choice = |i: &usize| !mode.uses_allowed() || batch.next_allowed.get(*i).map_or(0, |m| m.count_ones()) > 1;
    let online = if mode.uses_online_next() {
        target.iter().copied().filter(choice).collect()
    } else {
        Vec::new()
    };
    NextRows { target, online }
}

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
        // A terminal transition bootstraps nothing, and reads no next-state row (`next_rows`).
        let boot = if batch.dones[i] {
            0.0
        } else {
            let row = i * a_n..(i + 1) * a_n;
            let allowed = batch.next_allowed.get(i).copied().unwrap_or(0);
            let a_next = mode.next_action(
                hq.online_next.map(|qo| &qo[row]),
                allowed,
                batch.next_baseline_actions[i] as usize,
            );
            discounts[i] * hq.target_next[i * a_n + a_next]
        };
        let y = (batch.rewards[i] + boot).clamp(q_lo, q_hi);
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

/// Whether head `e` of `heads` reads the row of a transition with bootstrap mask `mask`: its mask
/// keeps it, or no head's does (then [`priorities`] averages every head's |TD|). No training
/// result depends on any other (head, transition) pair, so a backend may leave those uncomputed
/// (the native backend does: a fifth of the forward work at p = 0.8); the diagnostics average over
/// the pairs read ([`read_means`]).
pub fn head_reads(mask: u16, e: usize, heads: usize) -> bool {
    let m = mask & ((1u32 << heads) - 1) as u16;
    m == 0 || m >> e & 1 == 1
}

/// The rows head `e` of `heads` reads ([`head_reads`]), in order.
pub fn head_rows(masks: &[u16], e: usize, heads: usize) -> Vec<usize> {
    (0..masks.len()).filter(|&i| head_reads(masks[i], e, heads)).collect()
}

/// The diagnostics over the (head, transition) pairs read ([`head_reads`]), `tds` and `q` as
/// `[head][transition]`: mean |TD|, mean Q(s, a), and the mean over transitions of the variance
/// of Q(s, a) across the heads that read it (population variance, as the UBRL rule's σ²).
pub fn read_means(tds: &[&[f32]], q: &[&[f32]], masks: &[u16]) -> (f32, f32, f32) {
    let heads = q.len().min(tds.len());
    if heads == 0 || masks.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    let (mut abs_td, mut pairs, mut sum, mut var) = (0f64, 0usize, 0f64, 0f64);
    for (i, &mask) in masks.iter().enumerate() {
        let read = || (0..heads).filter(move |&e| head_reads(mask, e, heads));
        abs_td += read().map(|e| tds[e][i].abs() as f64).sum::<f64>();
        pairs += read().count();
        let qs: Vec<f32> = read().map(|e| q[e][i]).collect();
        let (m, v) = head_mean_var(qs.into_iter());
        sum += m as f64;
        var += v as f64;
    }
    let n = masks.len() as f64;
    (
        (abs_td / pairs.max(1) as f64) as f32,
        (sum / n) as f32,
        (var / n) as f32,
    )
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
    fn next_rows_leave_out_terminals_and_fixed_choices() {
        // Row 0: live, two actions allowed; row 1: terminal; row 2: live, π_rb(s′) alone allowed.
        let b = TrainBatch {
            states: vec![0.0; 3],
            next_states: vec![0.0; 3],
            actions: vec![0, 1, 0],
            rewards: vec![0.0, 1.0, 0.0],
            dones: vec![false, true, false],
            next_baseline_actions: vec![0, 1, 1],
            horizons: Vec::new(),
            masks: vec![1; 3],
            next_allowed: vec![0b11, 0b11, 0b10],
            weights: vec![1.0; 3],
        };
        let rows = |mode| next_rows(mode, &b);
        assert_eq!(
            rows(TargetMode::Bounded),
            NextRows {
                target: vec![0, 2],
                online: vec![0]
            }
        );
        assert_eq!(
            rows(TargetMode::Double),
            NextRows {
                target: vec![0, 2],
                online: vec![0, 2]
            }
        );
        assert_eq!(
            rows(TargetMode::Baseline),
            NextRows {
                target: vec![0, 2],
                online: vec![]
            }
        );
    }

    proptest::proptest! {
        /// Whatever the rows `next_rows` leaves out hold (NaN here), every head's TD errors, loss
        /// and gradient are the same bits: a backend may skip computing them.
        #[test]
        fn head_loss_reads_only_the_next_rows(
            rows in proptest::collection::vec((0u8..4, proptest::bool::ANY, 1u16..16, 0.0f32..1.0), 1..24),
            values in proptest::collection::vec(-1.0f32..2.0, 3 * 24 * 4),
            mode in proptest::sample::select(vec![TargetMode::Baseline, TargetMode::Double, TargetMode::Bounded]),
        ) {
            let (n, a_n) = (rows.len(), 4);
            let b = TrainBatch {
                states: vec![0.0; n],
                next_states: vec![0.0; n],
                actions: rows.iter().map(|r| r.0).collect(),
                rewards: rows.iter().map(|r| r.3).collect(),
                dones: rows.iter().map(|r| r.1).collect(),
                next_baseline_actions: rows.iter().map(|r| r.2.trailing_zeros() as u8).collect(),
                horizons: (0..n as u32).map(|i| 1 + i % 5).collect(),
                masks: (0..n as u16).map(|i| i % 3).collect(),
                next_allowed: rows.iter().map(|r| r.2).collect(),
                weights: vec![1.0; n],
            };
            let (q, rest) = values.split_at(n * a_n);
            let (tn, on) = (&rest[..n * a_n], &rest[24 * a_n..24 * a_n + n * a_n]);
            let keep = next_rows(mode, &b);
            let blank = |v: &[f32], live: &[usize]| -> Vec<f32> {
                let mut out = vec![f32::NAN; v.len()];
                for &i in live {
                    out[i * a_n..(i + 1) * a_n].copy_from_slice(&v[i * a_n..(i + 1) * a_n]);
                }
                out
            };
            let (tn_b, on_b) = (blank(tn, &keep.target), blank(on, &keep.online));
            let discounts = discounts(0.9, &b.horizons, n);
            for e in 0..2 {
                let run = |t: &[f32], o: &[f32]| {
                    let hq = HeadQ { q, target_next: t, online_next: mode.uses_online_next().then_some(o) };
                    let l = head_loss(e, a_n, mode, [0.0, 1.0], &discounts, &b, &hq);
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    (bits(&l.tds), l.loss.to_bits(), bits(&l.grad))
                };
                proptest::prop_assert_eq!(run(tn, on), run(&tn_b, &on_b));
            }
        }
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
    fn diagnostics_average_the_pairs_read() {
        let (a, b) = ([0.0f32, 1.0, 3.0], [1.0f32, 1.0, f32::NAN]);
        let (ta, tb) = ([-0.5f32, 0.5, 1.0], [0.25f32, -0.25, f32::NAN]);
        // Row 0: no head's mask (both read it) → mean 0.5, variance 0.25; row 1: both → mean 1,
        // variance 0; row 2: head 0 alone (head 1's value is never read) → mean 3, variance 0.
        let masks = [0, 0b11, 0b01];
        let (abs_td, mean_q, var) = read_means(&[&ta, &tb], &[&a, &b], &masks);
        assert!(
            (abs_td - (0.5 + 0.25 + 0.5 + 0.25 + 1.0) / 5.0).abs() < 1e-7,
            "{abs_td}"
        );
        assert!((mean_q - (0.5 + 1.0 + 3.0) / 3.0).abs() < 1e-7, "{mean_q}");
        assert!((var - 0.25 / 3.0).abs() < 1e-7, "{var}");
        assert_eq!(read_means(&[], &[], &masks), (0.0, 0.0, 0.0));
        // Bits past the heads keep nothing: every head reads such a row, as `priorities` averages.
        assert!(head_reads(0b100, 0, 2) && head_reads(0b100, 1, 2));
        assert_eq!(head_rows(&masks, 1, 2), vec![0, 1]);
    }
}
