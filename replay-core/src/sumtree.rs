//! Array-backed, eight-way sum and min trees (Schaul et al.'s proportional
//! prioritized replay). Pure data structure: no IO, no randomness.

/// Fan-out of the tree: eight f64 children fill one 64-byte cache line, so a descent or an update
/// touches one line per level, and 1M leaves need 7 levels instead of a binary tree's 20.
const FAN: usize = 8;

/// Sum tree and min tree over the same leaves, stored level by level (root first). Parents are
/// recomputed from their children on every update (never adjusted by deltas), so sums cannot drift.
#[derive(Clone, Debug)]
pub struct SumMinTree {
    leaves: usize,
    /// `sum[l]` / `min[l]`: the nodes of level `l`; the last level holds the leaves.
    sum: Vec<Vec<f64>>,
    min: Vec<Vec<f64>>,
}

impl SumMinTree {
    /// A tree with room for `capacity` leaves, all zero (and +inf in the min tree).
    pub fn new(capacity: usize) -> SumMinTree {
        let mut leaves = 1;
        let mut widths = vec![1];
        while leaves < capacity.max(1) {
            leaves *= FAN;
            widths.push(leaves);
        }
        SumMinTree {
            leaves,
            sum: widths.iter().map(|&w| vec![0.0; w]).collect(),
            min: widths.iter().map(|&w| vec![f64::INFINITY; w]).collect(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.leaves
    }

    fn depth(&self) -> usize {
        self.sum.len() - 1
    }

    pub fn total(&self) -> f64 {
        self.sum[0][0]
    }

    /// Smallest value among set leaves (+inf when none is set).
    pub fn min(&self) -> f64 {
        self.min[0][0]
    }

    pub fn get(&self, i: usize) -> f64 {
        self.sum[self.depth()][i]
    }

    fn repair(&mut self, level: usize, node: usize) {
        let c = node * FAN;
        let (s, m) = {
            let cs = &self.sum[level + 1][c..c + FAN];
            let cm = &self.min[level + 1][c..c + FAN];
            (cs.iter().sum::<f64>(), cm.iter().fold(f64::INFINITY, |a, &b| a.min(b)))
        };
        self.sum[level][node] = s;
        self.min[level][node] = m;
    }

    /// Set leaf `i` to `v` (`v >= 0`); `None` clears it (sum 0, min +inf).
    pub fn set(&mut self, i: usize, v: Option<f64>) {
        let d = self.depth();
        self.sum[d][i] = v.unwrap_or(0.0);
        self.min[d][i] = v.unwrap_or(f64::INFINITY);
        let mut node = i;
        for level in (0..d).rev() {
            node /= FAN;
            self.repair(level, node);
        }
    }

    /// Set a contiguous run of leaves starting at `start`, then repair the parents level by level once:
    /// O(n + depth) node updates instead of O(n * depth).
    pub fn set_range(&mut self, start: usize, values: &[f64]) {
        if values.is_empty() {
            return;
        }
        let d = self.depth();
        self.sum[d][start..start + values.len()].copy_from_slice(values);
        self.min[d][start..start + values.len()].copy_from_slice(values);
        let (mut lo, mut hi) = (start, start + values.len() - 1);
        for level in (0..d).rev() {
            lo /= FAN;
            hi /= FAN;
            for node in lo..=hi {
                self.repair(level, node);
            }
        }
    }

    /// The leaf whose prefix-sum interval contains `u` (`0 <= u < total`). Values outside the range are
    /// clamped, and the descent never ends on an empty leaf while the tree holds any mass.
    pub fn find(&self, u: f64) -> usize {
        let mut u = u.clamp(0.0, self.total());
        let mut node = 0;
        for level in 1..=self.depth() {
            let c = node * FAN;
            let kids = &self.sum[level][c..c + FAN];
            // Last child with mass: the fallback when rounding leaves `u` at or past the end.
            let mut pick = c + kids.iter().rposition(|&v| v > 0.0).unwrap_or(0);
            for (j, &v) in kids.iter().enumerate() {
                if u < v {
                    pick = c + j;
                    break;
                }
                u -= v;
            }
            node = pick;
        }
        node
    }

    /// [`find`](Self::find) for many values at once, level by level: the loads of different values
    /// are independent, so the memory system serves them in parallel instead of one dependent chain
    /// after another (the difference between DRAM latency and bandwidth at 1M leaves).
    pub fn find_many(&self, us: &[f64], out: &mut Vec<usize>, rem: &mut Vec<f64>) {
        let total = self.total();
        out.clear();
        out.resize(us.len(), 0);
        rem.clear();
        rem.extend(us.iter().map(|u| u.clamp(0.0, total)));
        for level in 1..=self.depth() {
            let row = &self.sum[level];
            for node in out.iter() {
                prefetch(row.as_ptr().wrapping_add(*node * FAN), 1);
            }
            for (node, u) in out.iter_mut().zip(rem.iter_mut()) {
                let c = *node * FAN;
                let kids = &row[c..c + FAN];
                let mut pick = c + kids.iter().rposition(|&v| v > 0.0).unwrap_or(0);
                for (j, &v) in kids.iter().enumerate() {
                    if *u < v {
                        pick = c + j;
                        break;
                    }
                    *u -= v;
                }
                *node = pick;
            }
        }
    }

    /// Set many leaves, then repair each affected parent once per level (shared ancestors near the
    /// root are recomputed once, not once per leaf). `slots` need not be sorted or distinct; for a
    /// repeated slot the last value wins.
    pub fn set_many(&mut self, slots: &[usize], values: &[f64], scratch: &mut Vec<usize>) {
        let d = self.depth();
        for (&i, &v) in slots.iter().zip(values) {
            self.sum[d][i] = v;
            self.min[d][i] = v;
        }
        scratch.clear();
        scratch.extend(slots.iter().map(|&i| i / FAN));
        scratch.sort_unstable();
        scratch.dedup();
        for level in (0..d).rev() {
            for &k in scratch.iter() {
                prefetch(self.sum[level + 1].as_ptr().wrapping_add(k * FAN), 1);
                prefetch(self.min[level + 1].as_ptr().wrapping_add(k * FAN), 1);
            }
            for &k in scratch.iter() {
                self.repair(level, k);
            }
            // Parents of a sorted list stay sorted: dividing keeps order, so dedup suffices.
            for v in scratch.iter_mut() {
                *v /= FAN;
            }
            scratch.dedup();
        }
    }

    /// Check every internal node against its children (tests and snapshot restore).
    pub fn consistent(&self, tol: f64) -> bool {
        (0..self.depth()).all(|level| {
            (0..self.sum[level].len()).all(|node| {
                let c = node * FAN;
                let s: f64 = self.sum[level + 1][c..c + FAN].iter().sum();
                let m = self.min[level + 1][c..c + FAN]
                    .iter()
                    .fold(f64::INFINITY, |a, &b| a.min(b));
                (self.sum[level][node] - s).abs() <= tol * s.abs().max(1.0) && self.min[level][node] == m
            })
        })
    }
}

/// Hint the CPU to start loading `bytes` bytes at `p` into cache. Sampling reads 64 random items from
/// a buffer far larger than any cache; issuing every load before using any of them turns 64
/// sequential DRAM latencies into one.
#[inline(always)]
pub(crate) fn prefetch<T>(p: *const T, bytes: usize) {
    #[cfg(target_arch = "x86_64")]
    for off in (0..bytes).step_by(64) {
        // SAFETY: prefetch never faults, even on an invalid address; SSE is baseline on x86_64.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>((p as *const i8).wrapping_add(off))
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, bytes);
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
        fn batched_find_and_set_agree_with_single(vals in prop::collection::vec(0.0..10.0f64, 1..80),
                                                 us in prop::collection::vec(0.0..1.0f64, 1..20),
                                                 upd in prop::collection::vec((0usize..80, 0.0..10.0f64), 0..30)) {
            let mut a = SumMinTree::new(vals.len());
            a.set_range(0, &vals);
            let mut b = a.clone();
            prop_assume!(a.total() > 0.0);
            let targets: Vec<f64> = us.iter().map(|u| u * a.total()).collect();
            let (mut out, mut rem) = (vec![], vec![]);
            a.find_many(&targets, &mut out, &mut rem);
            for (t, &o) in targets.iter().zip(&out) {
                prop_assert_eq!(a.find(*t), o);
            }
            let upd: Vec<(usize, f64)> = upd.into_iter().filter(|(i, _)| *i < vals.len()).collect();
            for &(i, v) in &upd { a.set(i, Some(v)); }
            let slots: Vec<usize> = upd.iter().map(|u| u.0).collect();
            let values: Vec<f64> = upd.iter().map(|u| u.1).collect();
            let mut scratch = vec![];
            b.set_many(&slots, &values, &mut scratch);
            prop_assert!(b.consistent(1e-12));
            prop_assert!((a.total() - b.total()).abs() < 1e-9);
            prop_assert_eq!(a.min(), b.min());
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
