//! Per-actor sequence accounting, pure: given (actor, incarnation, seq) of each arriving record,
//! decide whether it is new (and how many records were skipped before it), a duplicate of one
//! already taken, or an implausible number to refuse. Numbers are untrusted: nothing wraps, and a
//! refused number moves nothing.

use std::collections::{BTreeMap, HashMap};

/// Largest forward jump in one actor's sequence numbers counted as loss (2^24 transitions, far
/// beyond what an actor holds unacknowledged); a larger one is refused.
pub const MAX_SEQ_GAP: u64 = 1 << 24;

/// What to do with one arriving record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Admit {
    /// New; `lost` records of this stream were skipped just before it.
    New { lost: u64 },
    /// Its number was taken already (a retried or resent copy): drop it, count it.
    Duplicate,
    /// Too far ahead (or `u64::MAX`) to be real: refuse it; the stream stays where it was.
    Implausible { expected: u64 },
}

/// Every actor's incarnation and next expected sequence number.
#[derive(Clone, Debug, Default)]
pub struct Sequences {
    actors: HashMap<u32, (u32, u64)>,
    /// Restored from a snapshot without accounting: an actor's first number sets its baseline.
    baseline_from_first: bool,
}

impl Sequences {
    /// Continue from `known` (a snapshot's accounting); `baseline_from_first` when the snapshot had
    /// none, so the first number seen from each actor is taken as where it stands.
    pub fn new(known: &BTreeMap<u32, (u32, u64)>, baseline_from_first: bool) -> Sequences {
        Sequences {
            actors: known.iter().map(|(&k, &v)| (k, v)).collect(),
            baseline_from_first,
        }
    }

    pub fn admit(&mut self, actor: u32, incarnation: u32, seq: u64) -> Admit {
        let first = if self.baseline_from_first { seq } else { 0 };
        let entry = self.actors.entry(actor).or_insert((incarnation, first));
        if entry.0 != incarnation {
            // A restarted actor (new incarnation) counts from zero again.
            *entry = (incarnation, 0);
        }
        let expected = entry.1;
        if seq < expected {
            return Admit::Duplicate;
        }
        // `seq >= expected`, so the gap cannot wrap.
        let gap = seq - expected;
        if gap > MAX_SEQ_GAP || seq == u64::MAX {
            return Admit::Implausible { expected };
        }
        entry.1 = seq + 1;
        Admit::New { lost: gap }
    }

    /// Where a stream that is about to send `seq` should start instead, when `seq` lies past what
    /// this accounting holds of it (within [`MAX_SEQ_GAP`]): a service restored from a snapshot
    /// older than what it had acknowledged asks the sender for the rest again rather than count
    /// it lost. An unknown stream is expected at 0, unless first numbers set baselines.
    pub fn resend_from(&self, actor: u32, incarnation: u32, seq: u64) -> Option<u64> {
        let expected = match self.actors.get(&actor) {
            Some(&(inc, next)) if inc == incarnation => next,
            _ if self.baseline_from_first => return None,
            _ => 0,
        };
        (seq > expected && seq - expected <= MAX_SEQ_GAP).then_some(expected)
    }

    /// (incarnation, next expected) of `actor`, if seen.
    pub fn get(&self, actor: u32) -> Option<(u32, u64)> {
        self.actors.get(&actor).copied()
    }

    pub fn len(&self) -> usize {
        self.actors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actors.is_empty()
    }

    /// Every actor, ordered by id (what a snapshot keeps).
    pub fn to_map(&self) -> BTreeMap<u32, (u32, u64)> {
        self.actors.iter().map(|(&k, &v)| (k, v)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_order_numbers_are_new_and_repeats_are_duplicates() {
        let mut s = Sequences::default();
        assert_eq!(s.admit(1, 7, 0), Admit::New { lost: 0 });
        assert_eq!(s.admit(1, 7, 1), Admit::New { lost: 0 });
        assert_eq!(s.admit(1, 7, 0), Admit::Duplicate);
        assert_eq!(s.admit(1, 7, 1), Admit::Duplicate);
        assert_eq!(s.get(1), Some((7, 2)));
    }

    #[test]
    fn a_gap_is_loss_and_the_stream_goes_on_after_it() {
        let mut s = Sequences::default();
        s.admit(2, 1, 0);
        assert_eq!(s.admit(2, 1, 5), Admit::New { lost: 4 });
        assert_eq!(s.admit(2, 1, 3), Admit::Duplicate);
        assert_eq!(s.admit(2, 1, 6), Admit::New { lost: 0 });
    }

    #[test]
    fn a_new_incarnation_starts_at_zero_and_actors_are_independent() {
        let mut s = Sequences::default();
        for i in 0..10 {
            s.admit(3, 1, i);
        }
        assert_eq!(s.admit(3, 2, 0), Admit::New { lost: 0 });
        assert_eq!(s.admit(4, 9, 0), Admit::New { lost: 0 });
        assert_eq!(s.get(3), Some((2, 1)));
        assert_eq!(s.len(), 2);
    }

    #[test]
    fn a_stream_ahead_of_the_accounting_is_asked_to_resend_and_nothing_else_is() {
        let mut s = Sequences::default();
        for i in 0..5 {
            s.admit(1, 7, i);
        }
        assert_eq!(s.resend_from(1, 7, 5), None);
        assert_eq!(s.resend_from(1, 7, 3), None, "a retry is a duplicate, not a resend");
        assert_eq!(s.resend_from(1, 7, 9), Some(5));
        assert_eq!(
            s.resend_from(1, 8, 4),
            Some(0),
            "an incarnation the accounting never saw"
        );
        assert_eq!(s.resend_from(2, 1, 0), None);
        assert_eq!(
            s.resend_from(1, 7, 6 + MAX_SEQ_GAP),
            None,
            "implausible: refused elsewhere"
        );
        let known = s.to_map();
        assert_eq!(Sequences::new(&known, true).resend_from(3, 1, 40), None);
        assert_eq!(s.get(1), Some((7, 5)), "asking moves nothing");
    }

    #[test]
    fn implausible_numbers_move_nothing() {
        let mut s = Sequences::default();
        s.admit(0, 1, 0);
        for seq in [u64::MAX, 2 + MAX_SEQ_GAP, 1 << 40] {
            assert_eq!(s.admit(0, 1, seq), Admit::Implausible { expected: 1 }, "{seq}");
        }
        assert_eq!(s.admit(0, 1, 1 + MAX_SEQ_GAP), Admit::New { lost: MAX_SEQ_GAP });
    }

    #[test]
    fn a_restart_continues_from_the_snapshot_or_from_the_first_number() {
        let known: BTreeMap<u32, (u32, u64)> = [(5, (8, 100))].into_iter().collect();
        let mut s = Sequences::new(&known, false);
        assert_eq!(s.admit(5, 8, 90), Admit::Duplicate);
        assert_eq!(s.admit(5, 8, 100), Admit::New { lost: 0 });
        assert_eq!(s.admit(6, 1, 3), Admit::New { lost: 3 });
        let mut old = Sequences::new(&BTreeMap::new(), true);
        assert_eq!(old.admit(5, 8, 500), Admit::New { lost: 0 });
        assert_eq!(old.to_map()[&5], (8, 501));
    }
}
