//! Array-backed sum and min trees over a power-of-two number of leaves (Schaul et al.'s proportional
//! prioritized replay). Pure data structure: no IO, no randomness.

/// Sum tree and min tree over the same leaves. Parents are recomputed from their children on every
/// update (never adjusted by deltas), so the sums cannot drift.
#[derive(Clone, Debug)]
pub struct SumMinTree {
    leaves: usize,
    sum: Vec<f64>,
    min: Vec<f64>,
}

impl SumMinTree {
    /// A tree with room for `capacity` leaves, all zero (and +inf in the min tree).
    pub fn new(capacity: usize) -> SumMinTree {
        let leaves = capacity.max(1).next_power_of_two();
        SumMinTree {
            leaves,
            sum: vec![0.0; 2 * leaves],
            min: vec![f64::INFINITY; 2 * leaves],
        }
    }

    pub fn capacity(&self) -> usize {
        self.leaves
    }

    pub fn total(&self) -> f64 {
        self.sum[1]
    }

    /// Smallest value among set leaves (+inf when none is set).
    pub fn min(&self) -> f64 {
        self.min[1]
    }

    pub fn get(&self, i: usize) -> f64 {
        self.sum[self.leaves + i]
    }

    /// Set leaf `i` to `v` (`v >= 0`); `None` clears it (sum 0, min +inf).
    pub fn set(&mut self, i: usize, v: Option<f64>) {
        let mut k = self.leaves + i;
        self.sum[k] = v.unwrap_or(0.0);
        self.min[k] = v.unwrap_or(f64::INFINITY);
        k /= 2;
        while k >= 1 {
            self.sum[k] = self.sum[2 * k] + self.sum[2 * k + 1];
            self.min[k] = self.min[2 * k].min(self.min[2 * k + 1]);
            k /= 2;
        }
    }

    /// Set a contiguous run of leaves starting at `start`, then repair the parents level by level once:
    /// O(n + log capacity) instead of O(n log capacity).
    pub fn set_range(&mut self, start: usize, values: &[f64]) {
        if values.is_empty() {
            return;
        }
        for (j, &v) in values.iter().enumerate() {
            let k = self.leaves + start + j;
            self.sum[k] = v;
            self.min[k] = v;
        }
        let (mut lo, mut hi) = (self.leaves + start, self.leaves + start + values.len() - 1);
        while lo > 1 {
            lo /= 2;
            hi /= 2;
            for k in lo..=hi {
                self.sum[k] = self.sum[2 * k] + self.sum[2 * k + 1];
                self.min[k] = self.min[2 * k].min(self.min[2 * k + 1]);
            }
        }
    }

    /// The leaf whose prefix-sum interval contains `u` (`0 <= u < total`). Values outside the range are
    /// clamped, and the descent never enters an empty subtree.
    pub fn find(&self, u: f64) -> usize {
        let mut u = u.clamp(0.0, self.total());
        let mut k = 1;
        while k < self.leaves {
            let left = 2 * k;
            if u < self.sum[left] || self.sum[left + 1] <= 0.0 {
                k = left;
            } else {
                u -= self.sum[left];
                k = left + 1;
            }
        }
        k - self.leaves
    }

    /// Check every internal node against its children (tests and snapshot restore).
    pub fn consistent(&self, tol: f64) -> bool {
        (1..self.leaves).all(|k| {
            let s = self.sum[2 * k] + self.sum[2 * k + 1];
            (self.sum[k] - s).abs() <= tol * s.abs().max(1.0) && self.min[k] == self.min[2 * k].min(self.min[2 * k + 1])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[derive(Debug, Clone)]
    enum Op {
        Set(usize, f64),
        Clear(usize),
        Range(usize, Vec<f64>),
    }

    fn op() -> impl Strategy<Value = Op> {
        prop_oneof![
            (0..37usize, 0.0..100.0f64).prop_map(|(i, v)| Op::Set(i, v)),
            (0..37usize).prop_map(Op::Clear),
            (0..37usize, prop::collection::vec(0.0..100.0f64, 0..8)).prop_map(|(i, v)| Op::Range(i, v)),
        ]
    }

    proptest! {
        #[test]
        fn sums_and_mins_stay_consistent(ops in prop::collection::vec(op(), 1..200)) {
            let cap = 37;
            let mut t = SumMinTree::new(cap);
            let mut model: Vec<Option<f64>> = vec![None; t.capacity()];
            for o in ops {
                match o {
                    Op::Set(i, v) => { t.set(i, Some(v)); model[i] = Some(v); }
                    Op::Clear(i) => { t.set(i, None); model[i] = None; }
                    Op::Range(i, vs) => {
                        let vs: Vec<f64> = vs.into_iter().take(t.capacity() - i).collect();
                        t.set_range(i, &vs);
                        for (j, v) in vs.into_iter().enumerate() { model[i + j] = Some(v); }
                    }
                }
                prop_assert!(t.consistent(1e-12));
                let total: f64 = model.iter().flatten().sum();
                prop_assert!((t.total() - total).abs() <= 1e-9 * total.max(1.0));
                let min = model.iter().flatten().fold(f64::INFINITY, |a, &b| a.min(b));
                prop_assert_eq!(t.min(), min);
            }
        }

        #[test]
        fn find_lands_in_the_right_interval(vals in prop::collection::vec(0.0..10.0f64, 1..50), u in 0.0..1.0f64) {
            let mut t = SumMinTree::new(vals.len());
            t.set_range(0, &vals);
            prop_assume!(t.total() > 0.0);
            let target = u * t.total();
            let i = t.find(target);
            prop_assert!(vals[i] > 0.0, "landed on an empty leaf");
            let before: f64 = vals[..i].iter().sum();
            prop_assert!(before <= target + 1e-9 && target <= before + vals[i] + 1e-9);
        }
    }
}
