//! n-step transition assembly: one-step records of one episode in, records spanning up to n
//! decisions out (reward Σ γ^i r_{t+i}, `next_state` s_{t+n}, bootstrap discounted by γ^n).
//!
//! With a terminal-only reward and one-step targets, the reward moves back one decision per target
//! refresh; n-step records move it n decisions. Pure: no IO, no randomness.
//!
//! **Invariant**: every one-step record pushed comes out exactly once, as the start of one n-step
//! record, in order; an episode's end flushes its window, so no record spans two episodes.

use replay_core::Transition;
use std::collections::VecDeque;

/// Largest n a run may ask for (the record's `horizon` is one byte; longer spans gain nothing at
/// episodes of 30–150 decisions).
pub const N_MAX: u32 = 64;

/// The assembler for one actor's stream of decisions.
#[derive(Clone, Debug)]
pub struct NStep {
    n: usize,
    gamma: f32,
    window: VecDeque<Transition>,
}

impl NStep {
    /// `n` in 1..=[`N_MAX`] (validated by the run config); n = 1 passes records through unchanged.
    pub fn new(n: u32, gamma: f32) -> NStep {
        assert!((1..=N_MAX).contains(&n), "n-step horizon {n} outside 1..={N_MAX}");
        NStep {
            n: n as usize,
            gamma,
            window: VecDeque::with_capacity(n as usize),
        }
    }

    /// One-step records waiting for their n-th successor (a resumable worker saves them).
    pub fn pending(&self) -> impl Iterator<Item = &Transition> {
        self.window.iter()
    }

    /// Put back records from [`pending`](Self::pending) (a resumed worker).
    pub fn restore(&mut self, pending: impl IntoIterator<Item = Transition>) {
        self.window = pending.into_iter().collect();
        assert!(
            self.window.len() < self.n,
            "more pending records than the horizon holds"
        );
    }

    /// Add the one-step record of the next decision. `ended`: the episode is over after it (its
    /// `done` says whether to bootstrap: a time limit ends an episode without making it terminal).
    /// Ready n-step records are appended to `out`.
    pub fn push(&mut self, t: Transition, ended: bool, out: &mut Vec<Transition>) {
        self.window.push_back(t);
        if ended {
            self.flush(out);
        } else if self.window.len() == self.n {
            out.push(self.span());
            self.window.pop_front();
        }
    }

    /// Emit every pending record, spanning to the last decision pushed (an actor that stops
    /// mid-episode): they bootstrap from that state, as at a time limit.
    pub fn flush(&mut self, out: &mut Vec<Transition>) {
        while !self.window.is_empty() {
            out.push(self.span());
            self.window.pop_front();
        }
    }

    /// The record that starts at the window's first entry and spans the whole window.
    fn span(&self) -> Transition {
        let (first, last) = (self.window[0], *self.window.back().expect("window is not empty"));
        let mut t = first;
        let mut disc = 1f32;
        t.reward = 0.0;
        for s in &self.window {
            t.reward += disc * s.reward;
            disc *= self.gamma;
        }
        t.next_state = last.next_state;
        t.next_baseline_action = last.next_baseline_action;
        t.done = last.done;
        t.horizon = self.window.len() as u8;
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-step record of decision `k`: state [k], next state [k + 1], reward r.
    fn one(k: u32, r: f32, done: bool) -> Transition {
        let mut t = Transition::from_parts(&[k as f32], &[k as f32 + 1.0]);
        t.step = k;
        t.reward = r;
        t.done = done as u8;
        t.action = (k % 8) as u8;
        t.mask = k as u16;
        t.next_baseline_action = ((k + 1) % 8) as u8;
        t
    }

    fn run(n: u32, steps: &[(f32, bool, bool)]) -> Vec<Transition> {
        let mut a = NStep::new(n, 0.9);
        let mut out = Vec::new();
        for (k, &(r, done, ended)) in steps.iter().enumerate() {
            a.push(one(k as u32, r, done), ended, &mut out);
        }
        out
    }

    #[test]
    fn one_step_passes_records_through() {
        let steps = [(0.0, false, false), (0.0, false, false), (1.0, true, true)];
        let out = run(1, &steps);
        let want: Vec<Transition> = (0..3)
            .map(|k| one(k, steps[k as usize].0, steps[k as usize].1))
            .collect();
        assert_eq!(out, want);
    }

    /// Five decisions, the last terminal with reward 1, n = 3: hand-computed returns.
    #[test]
    fn an_episode_ending_mid_window_truncates_the_span() {
        let steps = [
            (0.0, false, false),
            (0.0, false, false),
            (0.0, false, false),
            (0.5, false, false),
            (1.0, true, true),
        ];
        let out = run(3, &steps);
        assert_eq!(out.len(), 5, "every decision starts exactly one record");
        let g = 0.9f32;
        // (start, horizon, reward, next state, done)
        let want = [
            (0, 3, 0.0, 3.0, 0),
            (1, 3, g * g * 0.5, 4.0, 0),
            (2, 3, g * 0.5 + g * g * 1.0, 5.0, 1),
            (3, 2, 0.5 + g * 1.0, 5.0, 1),
            (4, 1, 1.0, 5.0, 1),
        ];
        for (t, &(k, h, r, ns, d)) in out.iter().zip(&want) {
            assert_eq!(t.step, k);
            assert_eq!(t.horizon, h, "record {k}");
            assert!((t.reward - r).abs() < 1e-6, "record {k}: {} vs {r}", t.reward);
            assert_eq!(t.next_state[0], ns);
            assert_eq!(t.done, d);
            // The start's own fields are carried: state, action, bootstrap mask.
            assert_eq!((t.state[0], t.action, t.mask), (k as f32, (k % 8) as u8, k as u16));
            // The bootstrap's next baseline action is that of the span's last state.
            assert_eq!(t.next_baseline_action, ((ns as u32) % 8) as u8);
        }
    }

    /// A time limit ends the episode without a terminal state: the flushed records keep done = 0,
    /// so the learner bootstraps from the last state with γ^horizon.
    #[test]
    fn a_time_limit_flushes_without_terminating() {
        let steps = [(0.0, false, false), (0.0, false, false), (0.0, false, true)];
        let out = run(4, &steps);
        assert_eq!(out.iter().map(|t| t.horizon).collect::<Vec<_>>(), vec![3, 2, 1]);
        assert!(out.iter().all(|t| t.done == 0 && t.next_state[0] == 3.0));
    }

    #[test]
    fn pending_records_resume_exactly() {
        let steps: Vec<(f32, bool, bool)> = (0..9).map(|k| (k as f32 * 0.1, k == 8, k == 8)).collect();
        let whole = run(4, &steps);
        let mut a = NStep::new(4, 0.9);
        let mut out = Vec::new();
        for (k, &(r, d, e)) in steps.iter().enumerate().take(5) {
            a.push(one(k as u32, r, d), e, &mut out);
        }
        let saved: Vec<Transition> = a.pending().copied().collect();
        assert_eq!(saved.len(), 3);
        let mut b = NStep::new(4, 0.9);
        b.restore(saved);
        for (k, &(r, d, e)) in steps.iter().enumerate().skip(5) {
            b.push(one(k as u32, r, d), e, &mut out);
        }
        assert_eq!(out, whole);
    }
}
