//! Proportional prioritized replay (Schaul et al. 2016): FIFO storage over a sum/min tree, stratified
//! sampling, importance-sampling weights, priority updates keyed by insertion id, and a byte-exact
//! snapshot encoding. Pure: no IO, no clocks; randomness comes from the caller's generator.

use crate::record::Transition;
use crate::sumtree::{prefetch, SumMinTree};
use rand::Rng;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BufferError {
    #[error("invalid buffer config: {0}")]
    Config(String),
    #[error("cannot sample {want} items: the buffer holds none")]
    Empty { want: usize },
    #[error("batch size must be at least 1")]
    ZeroBatch,
    #[error("beta must lie in [0, 1], got {0}")]
    Beta(f32),
    #[error("{keys} keys but {priorities} priorities")]
    LengthMismatch { keys: usize, priorities: usize },
    #[error("priority {value} at position {pos} is not a finite non-negative number")]
    BadPriority { pos: usize, value: f32 },
    #[error("corrupt snapshot: {0}")]
    Snapshot(String),
}

/// Buffer settings (the authors used alpha 0.9, capacity 1M).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BufferConfig {
    pub capacity: usize,
    /// Priority exponent: P(i) ∝ p_i^alpha.
    pub alpha: f64,
    /// Floor added to every priority so nothing becomes unsampleable.
    pub eps: f64,
}

impl BufferConfig {
    pub fn validate(&self) -> Result<(), BufferError> {
        if self.capacity == 0 || self.capacity > (1 << 28) {
            return Err(BufferError::Config(format!(
                "capacity must be in 1..=2^28, got {}",
                self.capacity
            )));
        }
        if !(self.alpha.is_finite() && (0.0..=1.0).contains(&self.alpha)) {
            return Err(BufferError::Config(format!(
                "alpha must lie in [0, 1], got {}",
                self.alpha
            )));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(BufferError::Config(format!("eps must be positive, got {}", self.eps)));
        }
        Ok(())
    }
}

/// Lifetime counters (they go into snapshots and the `Stats` RPC).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub inserted: u64,
    pub sampled: u64,
    pub evicted: u64,
    pub priority_updates: u64,
    pub stale_updates: u64,
}

/// A sampled batch: the items, their keys (for `update_priorities`), their probabilities and
/// normalised importance weights. Reused across calls to avoid allocation.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub items: Vec<Transition>,
    pub keys: Vec<u64>,
    pub probs: Vec<f64>,
    pub weights: Vec<f32>,
}

const EMPTY: u64 = u64::MAX;

#[derive(Clone, Debug)]
pub struct PrioritizedBuffer {
    cfg: BufferConfig,
    items: Vec<Transition>,
    /// Insertion id stored in each slot (`EMPTY` if never used). Key = insertion id; slot = id % capacity.
    ids: Vec<u64>,
    tree: SumMinTree,
    next_id: u64,
    len: usize,
    /// Largest raw priority seen; new items without an initial priority get it.
    max_priority: f64,
    counters: Counters,
    // Scratch buffers reused across calls (hot path: no allocation per batch).
    scratch: Vec<f64>,
    rem: Vec<f64>,
    slots: Vec<usize>,
    parents: Vec<usize>,
}

impl PrioritizedBuffer {
    pub fn new(cfg: BufferConfig) -> Result<PrioritizedBuffer, BufferError> {
        cfg.validate()?;
        Ok(PrioritizedBuffer {
            // Allocated and written in full up front: the service's memory is resident from the start
            // and ingest never stalls on first-touch page faults (which otherwise cost more than the
            // insert itself while the buffer first fills).
            items: vec![Transition::default(); cfg.capacity],
            ids: vec![EMPTY; cfg.capacity],
            tree: SumMinTree::new(cfg.capacity),
            next_id: 0,
            len: 0,
            max_priority: 1.0,
            counters: Counters::default(),
            scratch: Vec::new(),
            rem: Vec::new(),
            slots: Vec::new(),
            parents: Vec::new(),
            cfg,
        })
    }

    pub fn config(&self) -> &BufferConfig {
        &self.cfg
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn counters(&self) -> Counters {
        self.counters
    }
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }
    /// Sum of p^alpha over stored items.
    pub fn total_priority(&self) -> f64 {
        self.tree.total()
    }

    /// p^alpha, computed in f32: priorities arrive as f32 anyway, and f32 `powf` costs half as much on
    /// the insert and update paths. The tree itself sums in f64.
    fn leaf_value(&self, p: f64) -> f64 {
        (p.max(self.cfg.eps) as f32).powf(self.cfg.alpha as f32) as f64
    }

    fn initial_priority(&mut self, t: &Transition) -> f64 {
        if t.init_priority > 0.0 {
            let p = t.init_priority as f64;
            self.max_priority = self.max_priority.max(p);
            p
        } else {
            self.max_priority
        }
    }

    fn place(&mut self, t: &Transition) -> (usize, u64) {
        let id = self.next_id;
        self.next_id += 1;
        let slot = (id % self.cfg.capacity as u64) as usize;
        self.items[slot] = *t;
        if self.len < self.cfg.capacity {
            self.len += 1;
        } else {
            self.counters.evicted += 1;
        }
        self.ids[slot] = id;
        self.counters.inserted += 1;
        (slot, id)
    }

    /// Insert one transition (validated by the caller); returns its key.
    pub fn insert(&mut self, t: &Transition) -> u64 {
        let p = self.initial_priority(t);
        let (slot, id) = self.place(t);
        let v = self.leaf_value(p);
        self.tree.set(slot, Some(v));
        id
    }

    /// Insert many transitions; the tree is repaired once per contiguous run of slots.
    /// Returns the key of the first one (keys are consecutive).
    pub fn insert_batch(&mut self, ts: &[Transition]) -> u64 {
        let first = self.next_id;
        let mut i = 0;
        while i < ts.len() {
            let start_slot = (self.next_id % self.cfg.capacity as u64) as usize;
            let run = (ts.len() - i).min(self.cfg.capacity - start_slot);
            let mut vals = std::mem::take(&mut self.scratch);
            vals.clear();
            for t in &ts[i..i + run] {
                let p = self.initial_priority(t);
                self.place(t);
                vals.push(self.leaf_value(p));
            }
            self.tree.set_range(start_slot, &vals);
            self.scratch = vals;
            i += run;
        }
        first
    }

    /// Stratified proportional sample of `n` items with importance weights (N·P(i))^−β for exponent
    /// `beta`, normalised by the batch's own largest weight, so the largest is exactly 1.
    ///
    /// Normalising by the largest weight the *whole buffer* could give (that of its lowest-priority
    /// item) made the batch weights shrink with the buffer's extreme: priorities near the floor
    /// (1e-6) at β → 1 gave mean weights of 1e-4 and gradients below Adam's ε, and learning stopped.
    pub fn sample_into(&mut self, n: usize, beta: f32, rng: &mut impl Rng, out: &mut Batch) -> Result<(), BufferError> {
        if n == 0 {
            return Err(BufferError::ZeroBatch);
        }
        if !(0.0..=1.0).contains(&beta) {
            return Err(BufferError::Beta(beta));
        }
        if self.len == 0 {
            return Err(BufferError::Empty { want: n });
        }
        out.items.clear();
        out.keys.clear();
        out.probs.clear();
        out.weights.clear();
        let total = self.tree.total();
        let seg = total / n as f64;
        let len = self.len as f64;
        let beta = beta as f64;
        // Phase 1: every descent at once (independent loads); phase 2: gather.
        let mut us = std::mem::take(&mut self.scratch);
        us.clear();
        us.extend((0..n).map(|i| (i as f64 + rng.gen::<f64>()) * seg));
        let (mut slots, mut rem) = (std::mem::take(&mut self.slots), std::mem::take(&mut self.rem));
        self.tree.find_many(&us, &mut slots, &mut rem);
        for &slot in &slots {
            let slot = slot.min(self.len - 1);
            prefetch(&self.items[slot], std::mem::size_of::<Transition>());
            prefetch(&self.ids[slot], 8);
        }
        for &slot in &slots {
            let slot = slot.min(self.len - 1);
            let p = self.tree.get(slot) / total;
            out.items.push(self.items[slot]);
            out.keys.push(self.ids[slot]);
            out.probs.push(p);
            out.weights.push((len * p).powf(-beta) as f32);
        }
        let max_w = out.weights.iter().fold(0f32, |m, &w| m.max(w));
        out.weights.iter_mut().for_each(|w| *w /= max_w);
        self.scratch = us;
        self.slots = slots;
        self.rem = rem;
        self.counters.sampled += n as u64;
        Ok(())
    }

    /// Convenience wrapper that allocates a fresh batch.
    pub fn sample(&mut self, n: usize, beta: f32, rng: &mut impl Rng) -> Result<Batch, BufferError> {
        let mut b = Batch::default();
        self.sample_into(n, beta, rng, &mut b)?;
        Ok(b)
    }

    /// Set new raw priorities for sampled keys. Keys whose item has since been evicted are ignored
    /// (counted as stale). The whole request is refused if any priority is NaN, infinite or negative,
    /// so a bad learner step cannot poison part of the tree.
    pub fn update_priorities(&mut self, keys: &[u64], priorities: &[f32]) -> Result<(u64, u64), BufferError> {
        if keys.len() != priorities.len() {
            return Err(BufferError::LengthMismatch {
                keys: keys.len(),
                priorities: priorities.len(),
            });
        }
        if let Some((pos, &value)) = priorities
            .iter()
            .enumerate()
            .find(|(_, p)| !(p.is_finite() && **p >= 0.0))
        {
            return Err(BufferError::BadPriority { pos, value });
        }
        let (mut applied, mut stale) = (0, 0);
        let mut slots = std::mem::take(&mut self.slots);
        let mut vals = std::mem::take(&mut self.scratch);
        slots.clear();
        vals.clear();
        for &k in keys {
            prefetch(&self.ids[(k % self.cfg.capacity as u64) as usize], 8);
        }
        for (&k, &p) in keys.iter().zip(priorities) {
            let slot = (k % self.cfg.capacity as u64) as usize;
            if k >= self.next_id || self.ids[slot] != k {
                stale += 1;
                continue;
            }
            let p = p as f64;
            self.max_priority = self.max_priority.max(p);
            slots.push(slot);
            vals.push(self.leaf_value(p));
            applied += 1;
        }
        let mut parents = std::mem::take(&mut self.parents);
        self.tree.set_many(&slots, &vals, &mut parents);
        self.parents = parents;
        self.slots = slots;
        self.scratch = vals;
        self.counters.priority_updates += applied;
        self.counters.stale_updates += stale;
        Ok((applied, stale))
    }

    /// Every stored item, in slot order (audits: which streams a buffer holds).
    pub fn items(&self) -> impl Iterator<Item = &Transition> {
        self.items[..self.len].iter()
    }

    /// The stored item with key `k`, if it is still in the buffer.
    pub fn get(&self, k: u64) -> Option<&Transition> {
        let slot = (k % self.cfg.capacity as u64) as usize;
        (slot < self.len && self.ids[slot] == k).then(|| &self.items[slot])
    }

    /// p^alpha of the stored item with key `k`.
    pub fn leaf(&self, k: u64) -> Option<f64> {
        self.get(k)
            .map(|_| self.tree.get((k % self.cfg.capacity as u64) as usize))
    }

    pub fn tree_consistent(&self) -> bool {
        self.tree.consistent(1e-9)
    }
}

// ---- snapshot encoding --------------------------------------------------------------------------

const MAGIC: &[u8; 8] = b"UBRLRPL\0";
const VERSION: u32 = 1;
const HEADER: usize = 8 + 4 + 4 + 8 * 3 + 8 * 2 + 8 * 5 + 8;
const ENTRY: usize = 8 + 8 + std::mem::size_of::<Transition>();

impl PrioritizedBuffer {
    /// Serialise everything (items, priorities, ids, counters) into one checksummed byte string.
    /// Layout: magic, version, record size, config, next id, max priority, counters, item count, then
    /// per stored slot in slot order (id, leaf value p^alpha, 312-byte record), then CRC-32 of all of it.
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(HEADER + self.len * ENTRY + 4);
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&VERSION.to_le_bytes());
        b.extend_from_slice(&(std::mem::size_of::<Transition>() as u32).to_le_bytes());
        b.extend_from_slice(&(self.cfg.capacity as u64).to_le_bytes());
        b.extend_from_slice(&self.cfg.alpha.to_le_bytes());
        b.extend_from_slice(&self.cfg.eps.to_le_bytes());
        b.extend_from_slice(&self.next_id.to_le_bytes());
        b.extend_from_slice(&self.max_priority.to_le_bytes());
        let c = &self.counters;
        for v in [c.inserted, c.sampled, c.evicted, c.priority_updates, c.stale_updates] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&(self.len as u64).to_le_bytes());
        for slot in 0..self.len {
            b.extend_from_slice(&self.ids[slot].to_le_bytes());
            b.extend_from_slice(&self.tree.get(slot).to_le_bytes());
            b.extend_from_slice(self.items[slot].as_bytes());
        }
        let crc = crc32fast::hash(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    /// Rebuild a buffer from [`encode`](Self::encode)'s output. Everything is checked (magic, version,
    /// record size, exact length, checksum, config, ids) before anything is built: a truncated or
    /// corrupt snapshot is refused whole.
    pub fn decode(bytes: &[u8]) -> Result<PrioritizedBuffer, BufferError> {
        let bad = |m: &str| BufferError::Snapshot(m.to_string());
        if bytes.len() < HEADER + 4 {
            return Err(bad(&format!(
                "{} bytes is shorter than the {}-byte header",
                bytes.len(),
                HEADER + 4
            )));
        }
        if &bytes[..8] != MAGIC {
            return Err(bad("not a replay snapshot (bad magic)"));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 4);
        let u32_at = |o: usize| u32::from_le_bytes(body[o..o + 4].try_into().unwrap());
        let u64_at = |o: usize| u64::from_le_bytes(body[o..o + 8].try_into().unwrap());
        let f64_at = |o: usize| f64::from_le_bytes(body[o..o + 8].try_into().unwrap());
        if u32_at(8) != VERSION {
            return Err(bad(&format!("unsupported version {}", u32_at(8))));
        }
        if u32_at(12) as usize != std::mem::size_of::<Transition>() {
            return Err(bad(&format!(
                "record size {} differs from this build's {}",
                u32_at(12),
                std::mem::size_of::<Transition>()
            )));
        }
        let len = u64_at(HEADER - 8) as usize;
        let want = HEADER + len.saturating_mul(ENTRY) + 4;
        if bytes.len() != want {
            return Err(bad(&format!(
                "length {} but the header promises {want} (truncated?)",
                bytes.len()
            )));
        }
        let crc = u32::from_le_bytes(tail.try_into().unwrap());
        if crc32fast::hash(body) != crc {
            return Err(bad("checksum mismatch"));
        }
        let cfg = BufferConfig {
            capacity: u64_at(16) as usize,
            alpha: f64_at(24),
            eps: f64_at(32),
        };
        cfg.validate().map_err(|e| bad(&e.to_string()))?;
        if len > cfg.capacity {
            return Err(bad("more items than capacity"));
        }
        let mut buf = PrioritizedBuffer::new(cfg)?;
        buf.next_id = u64_at(40);
        buf.max_priority = f64_at(48);
        let c = |i: usize| u64_at(56 + 8 * i);
        buf.counters = Counters {
            inserted: c(0),
            sampled: c(1),
            evicted: c(2),
            priority_updates: c(3),
            stale_updates: c(4),
        };
        let mut leaves = Vec::with_capacity(len);
        for slot in 0..len {
            let o = HEADER + slot * ENTRY;
            let id = u64_at(o);
            let v = f64_at(o + 8);
            if id >= buf.next_id || (id % cfg.capacity as u64) as usize != slot {
                return Err(bad(&format!("slot {slot} holds id {id}, which cannot live there")));
            }
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(&format!("slot {slot} has priority {v}")));
            }
            buf.items[slot] = Transition::from_bytes(&body[o + 16..o + ENTRY]).unwrap();
            buf.ids[slot] = id;
            leaves.push(v);
        }
        buf.len = len;
        buf.tree.set_range(0, &leaves);
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cfg(capacity: usize) -> BufferConfig {
        BufferConfig {
            capacity,
            alpha: 0.9,
            eps: 1e-6,
        }
    }

    fn item(tag: u64, prio: f32) -> Transition {
        Transition {
            seq: tag,
            init_priority: prio,
            obs_dim: 2,
            ..Default::default()
        }
    }

    #[test]
    fn fifo_eviction_and_stale_keys() {
        let mut b = PrioritizedBuffer::new(cfg(4)).unwrap();
        let keys: Vec<u64> = (0..6).map(|i| b.insert(&item(i, 1.0))).collect();
        assert_eq!(b.len(), 4);
        assert_eq!(b.counters().evicted, 2);
        assert!(b.get(keys[0]).is_none() && b.get(keys[1]).is_none());
        assert_eq!(b.get(keys[5]).unwrap().seq, 5);
        let (applied, stale) = b.update_priorities(&[keys[0], keys[5], 999], &[3.0, 2.0, 1.0]).unwrap();
        assert_eq!((applied, stale), (1, 2));
        assert!((b.leaf(keys[5]).unwrap() - 2f64.powf(0.9)).abs() < 1e-6);
        assert!(b.tree_consistent());
    }

    #[test]
    fn new_items_take_the_running_max() {
        let mut b = PrioritizedBuffer::new(cfg(8)).unwrap();
        let k0 = b.insert(&item(0, 0.0));
        assert!((b.leaf(k0).unwrap() - 1.0).abs() < 1e-12, "default max priority is 1");
        b.update_priorities(&[k0], &[5.0]).unwrap();
        let k1 = b.insert(&item(1, 0.0));
        assert!((b.leaf(k1).unwrap() - 5f64.powf(0.9)).abs() < 1e-5);
        let k2 = b.insert(&item(2, 0.5));
        assert!(
            (b.leaf(k2).unwrap() - 0.5f64.powf(0.9)).abs() < 1e-6,
            "the actor's priority wins"
        );
    }

    /// A few items near the priority floor elsewhere in the buffer must not shrink the weights of a
    /// batch whose own priorities (its TD errors) are ordinary: at β = 1 the old buffer-wide
    /// normalisation gave this batch a mean weight of about 1e-5.
    #[test]
    fn a_floor_priority_elsewhere_does_not_collapse_a_batch() {
        let mut b = PrioritizedBuffer::new(cfg(4096)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for i in 0..4000 {
            b.insert(&item(i, rng.gen_range(0.05..0.5)));
        }
        for i in 4000..4010 {
            b.insert(&item(i, 1e-6));
        }
        for _ in 0..20 {
            let batch = b.sample(64, 1.0, &mut rng).unwrap();
            let mean = batch.weights.iter().sum::<f32>() / 64.0;
            // Ordinary priorities span a factor 10, so (p^0.9)^-1 spans under 8: weights stay near 1.
            assert!(mean > 0.1, "mean importance weight {mean} collapsed");
            assert!(batch.weights.iter().all(|&w| w > 0.0 && w <= 1.0));
        }
    }

    #[test]
    fn bad_requests_are_refused_without_side_effects() {
        let mut b = PrioritizedBuffer::new(cfg(8)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert_eq!(b.sample(4, 0.4, &mut rng).unwrap_err(), BufferError::Empty { want: 4 });
        let k = b.insert(&item(0, 1.0));
        assert_eq!(b.sample(0, 0.4, &mut rng).unwrap_err(), BufferError::ZeroBatch);
        assert!(matches!(b.sample(1, 1.5, &mut rng), Err(BufferError::Beta(_))));
        let before = b.leaf(k);
        assert!(matches!(
            b.update_priorities(&[k, k], &[1.0, f32::NAN]),
            Err(BufferError::BadPriority { pos: 1, .. })
        ));
        assert_eq!(b.leaf(k), before, "nothing applied");
        assert!(matches!(
            b.update_priorities(&[k], &[]),
            Err(BufferError::LengthMismatch { .. })
        ));
        assert!(PrioritizedBuffer::new(cfg(0)).is_err());
    }

    #[test]
    fn sampling_frequencies_match_priorities_chi_square() {
        // 20 items with priorities 1..=20, alpha 1: P(i) = i / 210. 64-item batches, 3000 batches.
        let mut b = PrioritizedBuffer::new(BufferConfig {
            capacity: 32,
            alpha: 1.0,
            eps: 1e-6,
        })
        .unwrap();
        for i in 0..20 {
            b.insert(&item(i, (i + 1) as f32));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(12345);
        let mut counts = [0u64; 20];
        let mut batch = Batch::default();
        let batches = 3000;
        for _ in 0..batches {
            b.sample_into(64, 0.4, &mut rng, &mut batch).unwrap();
            for t in &batch.items {
                counts[t.seq as usize] += 1;
            }
        }
        let n = (64 * batches) as f64;
        let chi2: f64 = counts
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                let e = n * (i + 1) as f64 / 210.0;
                (c as f64 - e).powi(2) / e
            })
            .sum();
        // 19 degrees of freedom: the 99.9% quantile is 43.82. Stratification makes the statistic smaller
        // than for independent draws, never larger, so this bound is conservative.
        assert!(chi2 < 43.82, "chi-square {chi2}: {counts:?}");
        // And the sampler is not trivially uniform: the top item is drawn about 20x the bottom one.
        assert!(counts[19] > 15 * counts[0], "{counts:?}");
    }

    proptest! {
        #[test]
        fn is_weights_match_the_formula(prios in prop::collection::vec(0.01..10.0f32, 1..40), beta in 0.0..1.0f32, seed in 0u64..1000) {
            let mut b = PrioritizedBuffer::new(BufferConfig { capacity: 64, alpha: 0.7, eps: 1e-6 }).unwrap();
            for (i, &p) in prios.iter().enumerate() {
                b.insert(&item(i as u64, p));
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let batch = b.sample(16, beta, &mut rng).unwrap();
            let n = prios.len() as f64;
            let total: f64 = prios.iter().map(|&p| (p as f64).powf(0.7)).sum();
            let raw = |t: &Transition| (n * (prios[t.seq as usize] as f64).powf(0.7) / total).powf(-(beta as f64));
            let wmax = batch.items.iter().map(raw).fold(0f64, f64::max);
            for (t, &w) in batch.items.iter().zip(&batch.weights) {
                let want = raw(t) / wmax;
                prop_assert!((w as f64 - want).abs() < 1e-5 * want.max(1.0), "w {} want {}", w, want);
                prop_assert!(w <= 1.0 + 1e-6);
            }
            prop_assert!(batch.weights.contains(&1.0), "the batch's largest weight is 1");
        }

        #[test]
        fn buffer_stays_consistent_under_any_ops(ops in prop::collection::vec((0u8..3, 0.0..5.0f32, 1usize..20), 1..120)) {
            let mut b = PrioritizedBuffer::new(cfg(16)).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let mut tag = 0;
            for (kind, p, n) in ops {
                match kind {
                    0 => { b.insert(&item(tag, p)); tag += 1; }
                    1 => {
                        let items: Vec<Transition> = (0..n).map(|j| item(tag + j as u64, p)).collect();
                        b.insert_batch(&items);
                        tag += n as u64;
                    }
                    _ => {
                        if let Ok(batch) = b.sample(n, 0.5, &mut rng) {
                            let pr = vec![p; batch.keys.len()];
                            b.update_priorities(&batch.keys, &pr).unwrap();
                        }
                    }
                }
                prop_assert!(b.tree_consistent());
                prop_assert_eq!(b.len() as u64, tag.min(16));
                // Every stored item is reachable by its key and the newest is the last inserted.
                if tag > 0 {
                    prop_assert_eq!(b.get(tag - 1).map(|t| t.seq), Some(tag - 1));
                }
            }
            // A round trip through the snapshot encoding restores everything.
            let back = PrioritizedBuffer::decode(&b.encode()).unwrap();
            prop_assert_eq!(back.len(), b.len());
            prop_assert_eq!(back.counters(), b.counters());
            prop_assert!((back.total_priority() - b.total_priority()).abs() < 1e-9);
            for k in tag.saturating_sub(16)..tag {
                prop_assert_eq!(back.get(k), b.get(k));
                prop_assert_eq!(back.leaf(k), b.leaf(k));
            }
        }
    }

    #[test]
    fn truncated_or_corrupt_snapshots_are_refused() {
        let mut b = PrioritizedBuffer::new(cfg(8)).unwrap();
        for i in 0..5 {
            b.insert(&item(i, 1.0 + i as f32));
        }
        let bytes = b.encode();
        for cut in [0, 10, bytes.len() / 2, bytes.len() - 1] {
            let e = PrioritizedBuffer::decode(&bytes[..cut]).unwrap_err().to_string();
            assert!(e.starts_with("corrupt snapshot"), "{e}");
        }
        let mut flipped = bytes.clone();
        flipped[HEADER + 20] ^= 0x40;
        assert_eq!(
            PrioritizedBuffer::decode(&flipped).unwrap_err(),
            BufferError::Snapshot("checksum mismatch".into())
        );
        let mut magic = bytes.clone();
        magic[0] = b'X';
        assert!(PrioritizedBuffer::decode(&magic)
            .unwrap_err()
            .to_string()
            .contains("bad magic"));
    }
}
