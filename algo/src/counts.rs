//! The training-count estimator N_t(s, a) (paper section III.D, Eq. visit_times_thres): how many times
//! a state-action pair has been *trained* (sampled into an update batch), over a discretised state.
//!
//! Discretisation: every observation number is already normalised into [0, 1] (see `sim::obs`), so
//! the paper's step 0.1·(max − min) is `1 / bins` with `bins = 10`; cell index
//! `min(floor(v · bins), bins − 1)` per dimension, plus the action. The default is `bins = 20`
//! (half the paper's step): at 10 cells the ego's position falls into 18 m × 9 m cells and other
//! vehicles' into the same, so waiting before the junction and being inside it share a cell, and
//! N_t(s, a_rl) ≥ n_thres held for actions never tried in the situation at hand. Measured with
//! `learner train --frames 40000` (0.5 s decisions, Double DQN, τ = 50): UBRL 25.7% at 10 cells
//! against 61.7% at 20, baseline 63.0%. The authors' code counts samples in a box of about ±2 m
//! around the ego and ±5 m around other vehicles, which is finer still. One entry per distinct cell with
//! its count, so memory grows with distinct cells, not with samples. Counting is an ordered-map
//! update (the learner records 64 pairs per update); the box query of `radius` neighbouring cells
//! runs on an R-tree (`rstar`) bulk-loaded from the cells when first needed after a change. (Inserting
//! every new cell into the 33-dimensional R-tree directly made splits dominate: a resumed learner
//! managed 2 updates/s.)

use rstar::primitives::GeomWithData;
use rstar::{RTree, AABB};
use std::collections::BTreeMap;
use std::sync::OnceLock;

/// Observation dimensions a cell can hold (the record's maximum) plus one for the action.
pub const CELL_DIMS: usize = replay_obs_max() + 1;

const fn replay_obs_max() -> usize {
    32
}

/// A discretised (state, action) pair: small integer coordinates, unused dimensions zero. Stored as
/// f32 because the R-tree multiplies extents over all dimensions (an integer area overflows).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell(pub [f32; CELL_DIMS]);

impl rstar::Point for Cell {
    type Scalar = f32;
    const DIMENSIONS: usize = CELL_DIMS;
    fn generate(mut f: impl FnMut(usize) -> f32) -> Self {
        let mut c = [0.0; CELL_DIMS];
        for (i, v) in c.iter_mut().enumerate() {
            *v = f(i);
        }
        Cell(c)
    }
    fn nth(&self, i: usize) -> f32 {
        self.0[i]
    }
    fn nth_mut(&mut self, i: usize) -> &mut f32 {
        &mut self.0[i]
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CountError {
    #[error("invalid count config: {0}")]
    Config(String),
    #[error("corrupt count table: {0}")]
    Corrupt(String),
}

/// Discretisation settings.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CountConfig {
    /// Cells per observation dimension (10 = the paper's 0.1·(max − min); the default 20 halves the
    /// step, see the module docs).
    pub bins: u32,
    /// Query a box of ±radius cells around the pair (0 = the pair's own cell).
    pub radius: u32,
    /// Other vehicles' numbers (every dimension from `sim::config::EGO_DIMS` on) are counted in cells
    /// this many times wider than the ego's; it must divide `bins`. 1 = every dimension alike (the
    /// paper). `eval sweep --param vehicle_step` re-bins a trained table this way, which measures
    /// what a coarser bound over the traffic admits (README, "Choices where the paper is open").
    pub vehicle_step: u32,
    /// What one count is: every training use of a sample (`uses`, the authors' code: about
    /// replay_ratio × batch_size uses per stored transition) or each stored sample once, the first
    /// time it is trained (`samples`: in a deterministic world one visit is the truth).
    pub count: CountWhat,
}

/// What N_t counts (see [`CountConfig::count`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CountWhat {
    Uses,
    Samples,
}

impl Default for CountConfig {
    fn default() -> Self {
        CountConfig {
            bins: 20,
            radius: 0,
            vehicle_step: 1,
            count: CountWhat::Uses,
        }
    }
}

/// The replay keys already counted (`count = "samples"`): one bit per key. Keys are the buffer's
/// insertion numbers, consecutive from 0, so a bit vector is exact and small (300k keys = 37 KB).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeySet {
    words: Vec<u64>,
}

impl KeySet {
    /// Mark `k`; true when it was not marked before. A key at or past [`KEYS_MAX`] (no buffer
    /// inserts that many; a corrupt or hostile reply) is refused rather than allocated for.
    pub fn insert(&mut self, k: u64) -> Result<bool, CountError> {
        if k >= KEYS_MAX {
            return Err(CountError::Corrupt(format!("replay key {k} is past {KEYS_MAX}")));
        }
        let (w, b) = ((k / 64) as usize, k % 64);
        if w >= self.words.len() {
            self.words.resize(w + 1, 0);
        }
        let new = self.words[w] >> b & 1 == 0;
        self.words[w] |= 1 << b;
        Ok(new)
    }

    pub fn len(&self) -> u64 {
        self.words.iter().map(|w| w.count_ones() as u64).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `ubrl-keys1`, then the words little-endian.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = KEYS_MAGIC.to_vec();
        out.extend(self.words.iter().flat_map(|w| w.to_le_bytes()));
        out
    }

    pub fn from_bytes(b: &[u8]) -> Result<KeySet, CountError> {
        let body = b
            .strip_prefix(KEYS_MAGIC)
            .ok_or_else(|| CountError::Corrupt("not a counted-key set (bad magic)".into()))?;
        if !body.len().is_multiple_of(8) {
            return Err(CountError::Corrupt(format!(
                "counted-key set of {} bytes is not whole words",
                body.len()
            )));
        }
        Ok(KeySet {
            words: body
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
        })
    }
}

const KEYS_MAGIC: &[u8; 10] = b"ubrl-keys1";
/// Largest replay key a [`KeySet`] holds (2^32 keys: 512 MiB of bits at most).
pub const KEYS_MAX: u64 = 1 << 32;

type Entry = GeomWithData<Cell, u32>;

/// A cell's integer coordinates (the map key).
type Key = [u16; CELL_DIMS];

/// N_t(s, a) over discretised cells.
#[derive(Clone, Debug)]
pub struct TrainCounts {
    cfg: CountConfig,
    obs_dim: usize,
    cells: BTreeMap<Key, u32>,
    /// The R-tree over `cells` for box queries, rebuilt after changes.
    tree: OnceLock<RTree<Entry>>,
    total: u64,
}

fn key(c: &Cell) -> Key {
    let mut k = [0u16; CELL_DIMS];
    for (d, v) in k.iter_mut().zip(c.0) {
        *d = v as u16;
    }
    k
}

fn cell_of(k: &Key) -> Cell {
    let mut c = [0f32; CELL_DIMS];
    for (d, v) in c.iter_mut().zip(k) {
        *d = *v as f32;
    }
    Cell(c)
}

impl TrainCounts {
    pub fn new(cfg: CountConfig, obs_dim: usize) -> Result<TrainCounts, CountError> {
        if cfg.bins < 1 || cfg.bins > 1000 {
            return Err(CountError::Config(format!(
                "bins must be in 1..=1000, got {}",
                cfg.bins
            )));
        }
        if cfg.vehicle_step < 1 || !cfg.bins.is_multiple_of(cfg.vehicle_step) {
            return Err(CountError::Config(format!(
                "vehicle_step must be a positive divisor of bins ({}), got {}",
                cfg.bins, cfg.vehicle_step
            )));
        }
        if obs_dim == 0 || obs_dim > CELL_DIMS - 1 {
            return Err(CountError::Config(format!(
                "obs_dim must be in 1..={}, got {obs_dim}",
                CELL_DIMS - 1
            )));
        }
        Ok(TrainCounts {
            cfg,
            obs_dim,
            cells: BTreeMap::new(),
            tree: OnceLock::new(),
            total: 0,
        })
    }

    pub fn config(&self) -> CountConfig {
        self.cfg
    }

    /// The table with `count` as what its counts mean (a loaded table reads as `uses`; the run's
    /// config says which it was).
    pub fn with_count(mut self, count: CountWhat) -> TrainCounts {
        self.cfg.count = count;
        self
    }

    /// The cell of `(s, a)`.
    pub fn cell(&self, s: &[f32], a: usize) -> Cell {
        let mut c = [0f32; CELL_DIMS];
        let b = self.cfg.bins as f32;
        let step = self.cfg.vehicle_step as f32;
        for (k, &v) in s.iter().take(self.obs_dim).enumerate() {
            c[k] = ((v.clamp(0.0, 1.0) * b).floor()).min(b - 1.0);
            if k >= sim::config::EGO_DIMS {
                c[k] = (c[k] / step).floor();
            }
        }
        c[CELL_DIMS - 1] = a as f32;
        Cell(c)
    }

    /// Count one training use of `(s, a)`.
    pub fn record(&mut self, s: &[f32], a: usize) {
        let k = key(&self.cell(s, a));
        self.total += 1;
        *self.cells.entry(k).or_insert(0) += 1;
        self.tree.take();
    }

    fn rtree(&self) -> &RTree<Entry> {
        self.tree
            .get_or_init(|| RTree::bulk_load(self.cells.iter().map(|(k, &n)| Entry::new(cell_of(k), n)).collect()))
    }

    /// N_t(s, a): the count of the pair's cell, or of the box of ±radius cells around it.
    pub fn count(&self, s: &[f32], a: usize) -> u32 {
        self.count_cell(&self.cell(s, a))
    }

    fn count_cell(&self, c: &Cell) -> u32 {
        let c = *c;
        if self.cfg.radius == 0 {
            return self.cells.get(&key(&c)).copied().unwrap_or(0);
        }
        let r = self.cfg.radius as f32;
        let mut lo = c;
        let mut hi = c;
        for k in 0..self.obs_dim {
            lo.0[k] -= r;
            hi.0[k] += r;
        }
        self.rtree()
            .locate_in_envelope(&AABB::from_corners(lo, hi))
            .map(|e| e.data)
            .fold(0u32, u32::saturating_add)
    }

    /// N_t(s, a) for every action a < `n_actions`, into `out` (cleared first): the state is
    /// discretised once and only the action coordinate changes.
    pub fn count_actions(&self, s: &[f32], n_actions: usize, out: &mut Vec<u32>) {
        out.clear();
        let mut c = self.cell(s, 0);
        for a in 0..n_actions {
            c.0[CELL_DIMS - 1] = a as f32;
            out.push(self.count_cell(&c));
        }
    }

    /// The same counts over cells `vehicle_step` times wider along the other vehicles' dimensions
    /// (a multiple of this table's own step that divides `bins`): exactly the table that training
    /// with that setting would have recorded, since every merged cell lies wholly inside one wider
    /// cell.
    pub fn coarsened(&self, vehicle_step: u32) -> Result<TrainCounts, CountError> {
        let old = self.cfg.vehicle_step;
        if !vehicle_step.is_multiple_of(old) {
            return Err(CountError::Config(format!(
                "vehicle_step {vehicle_step} is not a multiple of the table's own {old}"
            )));
        }
        let mut t = TrainCounts::new(
            CountConfig {
                vehicle_step,
                ..self.cfg
            },
            self.obs_dim,
        )?;
        let f = (vehicle_step / old) as u16;
        for (k, &n) in &self.cells {
            let mut c = *k;
            for v in c.iter_mut().take(self.obs_dim).skip(sim::config::EGO_DIMS) {
                *v /= f;
            }
            *t.cells.entry(c).or_insert(0) += n;
        }
        t.total = self.total;
        Ok(t)
    }

    /// Distinct cells stored.
    pub fn cells(&self) -> usize {
        self.cells.len()
    }

    /// Training uses recorded.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Approximate resident size: map entries (key, count, node overhead) plus the R-tree when built.
    pub fn memory_bytes(&self) -> usize {
        let map = self.cells() * (std::mem::size_of::<Key>() + 4 + 16);
        let tree = self
            .tree
            .get()
            .map_or(0, |t| t.size() * std::mem::size_of::<Entry>() * 4 / 3);
        map + tree
    }

    /// Compact binary form (checkpoints, the broadcast to actors): magic and version, config (bins,
    /// radius, and in version 2 vehicle_step), obs_dim, total, cell count, then (the obs_dim + 1 used
    /// coordinates as u16, count u32) per cell, CRC-32. A table with `vehicle_step = 1` is written as
    /// version 1, byte for byte what earlier builds wrote.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(40 + self.cells() * (2 * (self.obs_dim + 1) + 4));
        let v2 = self.cfg.vehicle_step != 1;
        b.extend_from_slice(if v2 { b"UBRLCNT2" } else { b"UBRLCNT1" });
        b.extend_from_slice(&self.cfg.bins.to_le_bytes());
        b.extend_from_slice(&self.cfg.radius.to_le_bytes());
        if v2 {
            b.extend_from_slice(&self.cfg.vehicle_step.to_le_bytes());
        }
        b.extend_from_slice(&(self.obs_dim as u32).to_le_bytes());
        b.extend_from_slice(&self.total.to_le_bytes());
        b.extend_from_slice(&(self.cells() as u64).to_le_bytes());
        for (c, n) in &self.cells {
            for v in &c[..self.obs_dim] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.extend_from_slice(&c[CELL_DIMS - 1].to_le_bytes());
            b.extend_from_slice(&n.to_le_bytes());
        }
        let crc = crc32fast::hash(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    pub fn from_bytes(b: &[u8]) -> Result<TrainCounts, CountError> {
        let bad = |m: String| CountError::Corrupt(m);
        let v2 = b.get(..8) == Some(b"UBRLCNT2");
        if b.len() < 40 + 4 * v2 as usize || !(v2 || &b[..8] == b"UBRLCNT1") {
            return Err(bad("not a count table (bad magic or too short)".into()));
        }
        let (body, tail) = b.split_at(b.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(tail.try_into().unwrap()) {
            return Err(bad("checksum mismatch".into()));
        }
        let u32_at = |o: usize| u32::from_le_bytes(body[o..o + 4].try_into().unwrap());
        let u64_at = |o: usize| u64::from_le_bytes(body[o..o + 8].try_into().unwrap());
        // Version 2 inserts vehicle_step after radius; everything after shifts by 4 bytes.
        let h = 4 * v2 as usize;
        let cfg = CountConfig {
            bins: u32_at(8),
            radius: u32_at(12),
            vehicle_step: if v2 { u32_at(16) } else { 1 },
            // What a count means is the run's setting, not the table's geometry: not stored.
            count: CountWhat::Uses,
        };
        let obs_dim = u32_at(16 + h) as usize;
        let mut t = TrainCounts::new(cfg, obs_dim).map_err(|e| bad(e.to_string()))?;
        t.total = u64_at(20 + h);
        let n = u64_at(28 + h) as usize;
        let rec = 2 * (obs_dim + 1) + 4;
        if body.len() != 36 + h + n.saturating_mul(rec) {
            return Err(bad(format!("length {} does not match {n} cells", b.len())));
        }
        // Collected, then built in one go: the cells arrive in the map's order (`to_bytes`), which
        // `BTreeMap::from_iter` builds from without a search per cell (a decode a second per actor).
        let mut read = Vec::with_capacity(n);
        for i in 0..n {
            let o = 36 + h + i * rec;
            let mut c = [0u16; CELL_DIMS];
            for (k, v) in c.iter_mut().take(obs_dim).enumerate() {
                *v = u16::from_le_bytes(body[o + 2 * k..o + 2 * k + 2].try_into().unwrap());
            }
            let a = o + 2 * obs_dim;
            c[CELL_DIMS - 1] = u16::from_le_bytes(body[a..a + 2].try_into().unwrap());
            let outside = c.iter().take(obs_dim).enumerate().any(|(k, &v)| {
                let cells = if k >= sim::config::EGO_DIMS {
                    cfg.bins / cfg.vehicle_step
                } else {
                    cfg.bins
                };
                v as u32 >= cells
            });
            if outside {
                return Err(bad(format!("cell {i} lies outside the {} bins", cfg.bins)));
            }
            read.push((c, u32_at(a + 2)));
        }
        t.cells = read.into_iter().collect();
        if t.cells.len() != n {
            return Err(bad("duplicate cells".into()));
        }
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_sets_mark_once_round_trip_and_refuse_wild_keys() {
        let mut k = KeySet::default();
        assert!(k.insert(5).unwrap());
        assert!(!k.insert(5).unwrap());
        assert!(k.insert(700).unwrap());
        assert_eq!(k.len(), 2);
        assert_eq!(KeySet::from_bytes(&k.to_bytes()).unwrap(), k);
        assert!(k.insert(KEYS_MAX).is_err());
        assert_eq!(k.len(), 2, "a refused key changes nothing");
        let b = k.to_bytes();
        assert!(KeySet::from_bytes(&b[..b.len() - 3]).is_err());
        assert!(KeySet::from_bytes(b"garbage").is_err());
    }
    use proptest::prelude::*;

    #[test]
    fn counts_cells_not_samples() {
        let mut t = TrainCounts::new(
            CountConfig {
                bins: 10,
                ..CountConfig::default()
            },
            4,
        )
        .unwrap();
        let s = [0.01, 0.52, 0.99, 1.0];
        for _ in 0..5 {
            t.record(&s, 3);
        }
        // Same cell (every coordinate within the same tenth), same action: counted together.
        t.record(&[0.09, 0.55, 0.91, 0.95], 3);
        assert_eq!(t.count(&s, 3), 6);
        assert_eq!(t.count(&s, 2), 0, "other actions are separate");
        assert_eq!(t.count(&[0.11, 0.52, 0.99, 1.0], 3), 0, "the neighbouring cell");
        assert_eq!(t.cells(), 1);
        assert_eq!(t.total(), 6);
        let wide = TrainCounts {
            cfg: CountConfig {
                bins: 10,
                radius: 1,
                ..CountConfig::default()
            },
            ..t.clone()
        };
        assert_eq!(
            wide.count(&[0.11, 0.52, 0.99, 1.0], 3),
            6,
            "the box reaches the neighbour"
        );
    }

    #[test]
    fn count_actions_equals_count_per_action() {
        for radius in [0, 1] {
            let mut t = TrainCounts::new(
                CountConfig {
                    bins: 10,
                    radius,
                    ..CountConfig::default()
                },
                3,
            )
            .unwrap();
            for i in 0..50u32 {
                let s = [(i % 7) as f32 / 7.0, 0.5, (i % 3) as f32 / 3.0];
                t.record(&s, (i % 5) as usize);
            }
            let mut out = vec![99];
            for s in [[0.0, 0.5, 0.0], [0.3, 0.5, 0.4], [0.9, 0.1, 0.9]] {
                t.count_actions(&s, 6, &mut out);
                let each: Vec<u32> = (0..6).map(|a| t.count(&s, a)).collect();
                assert_eq!(out, each, "radius {radius}");
            }
        }
    }

    /// A 16-number table after `n` records spread over a few cells and all 8 actions.
    fn recorded(n: usize) -> TrainCounts {
        let mut t = TrainCounts::new(CountConfig::default(), 16).unwrap();
        for i in 0..n {
            let s: Vec<f32> = (0..16).map(|k| ((i * 7 + k * 3) % 10) as f32 / 10.0).collect();
            t.record(&s, i % 8);
        }
        t
    }

    /// The cells are read in any order (a table written in the map's order is the common case)
    /// and a cell that appears twice is refused, not summed or dropped.
    #[test]
    fn cells_in_any_order_decode_and_duplicates_are_refused() {
        let t = recorded(50);
        let (head, rec) = (36, 2 * 17 + 4);
        let b = t.to_bytes();
        let reseal = |mut body: Vec<u8>| {
            body.truncate(body.len() - 4);
            let crc = crc32fast::hash(&body);
            body.extend_from_slice(&crc.to_le_bytes());
            body
        };
        // Last cell first.
        let mut swapped = b.clone();
        let n = t.cells();
        let (first, last) = (head..head + rec, head + (n - 1) * rec..head + n * rec);
        let (a, z) = (b[first.clone()].to_vec(), b[last.clone()].to_vec());
        swapped[first.clone()].copy_from_slice(&z);
        swapped[last].copy_from_slice(&a);
        let back = TrainCounts::from_bytes(&reseal(swapped)).unwrap();
        assert_eq!(back.cells, t.cells);
        // The second cell replaced by a copy of the first.
        let mut twice = b.clone();
        twice[head + rec..head + 2 * rec].copy_from_slice(&a);
        assert_eq!(
            TrainCounts::from_bytes(&reseal(twice)).unwrap_err(),
            CountError::Corrupt("duplicate cells".into())
        );
    }

    #[test]
    fn round_trip_and_corruption() {
        let t = recorded(200);
        let b = t.to_bytes();
        let back = TrainCounts::from_bytes(&b).unwrap();
        assert_eq!(back.cells(), t.cells());
        assert_eq!(back.total(), t.total());
        let probe: Vec<f32> = (0..16).map(|k| ((7 + k * 3) % 10) as f32 / 10.0).collect();
        assert_eq!(back.count(&probe, 1), t.count(&probe, 1));
        assert!(TrainCounts::from_bytes(&b[..b.len() - 3]).is_err());
        let mut c = b.clone();
        c[50] ^= 1;
        assert_eq!(
            TrainCounts::from_bytes(&c).unwrap_err(),
            CountError::Corrupt("checksum mismatch".into())
        );
        assert!(TrainCounts::new(
            CountConfig {
                bins: 0,
                ..CountConfig::default()
            },
            16
        )
        .is_err());
    }

    /// A state of 7 ego numbers and 4 of one vehicle.
    fn veh_state(i: u32) -> Vec<f32> {
        (0..11).map(|k| ((i * 7 + k * 13) % 97) as f32 / 97.0).collect()
    }

    #[test]
    fn coarsened_tables_equal_training_with_wider_vehicle_cells() {
        let fine = CountConfig::default();
        let wide = CountConfig {
            vehicle_step: 4,
            ..fine
        };
        let (mut a, mut b) = (TrainCounts::new(fine, 11).unwrap(), TrainCounts::new(wide, 11).unwrap());
        for i in 0..3000 {
            a.record(&veh_state(i), (i % 3) as usize);
            b.record(&veh_state(i), (i % 3) as usize);
        }
        let c = a.coarsened(4).unwrap();
        assert_eq!(c.cells, b.cells);
        assert_eq!((c.total(), c.config()), (b.total(), wide));
        assert!(
            b.cells() < a.cells(),
            "wider cells merge: {} vs {}",
            b.cells(),
            a.cells()
        );
        // The ego's cells stay as fine: a state differing only in the ego's speed is another cell.
        let s = veh_state(5);
        let mut s2 = s.clone();
        s2[2] = (s2[2] + 0.1).min(1.0);
        assert!(b.cell(&s, 0) != b.cell(&s2, 0));
        // A vehicle moved to another fine cell of the same wide one: the same wide cell.
        let mut s3 = s.clone();
        s3[8] = (s[8] * 5.0).floor() / 5.0
            + if ((s[8] * 20.0).floor() as u32).is_multiple_of(4) {
                0.06
            } else {
                0.001
            };
        assert!(a.cell(&s, 0) != a.cell(&s3, 0));
        assert_eq!(b.cell(&s, 0), b.cell(&s3, 0));
        // Version 2 of the format round-trips; a step that is not a multiple, or not a divisor, is refused.
        let back = TrainCounts::from_bytes(&b.to_bytes()).unwrap();
        assert_eq!((&back.cells, back.config()), (&b.cells, wide));
        assert!(&b.to_bytes()[..8] == b"UBRLCNT2" && &a.to_bytes()[..8] == b"UBRLCNT1");
        assert!(b.coarsened(2).is_err());
        assert!(a.coarsened(3).is_err(), "3 does not divide 20 bins");
        assert!(TrainCounts::new(
            CountConfig {
                vehicle_step: 0,
                ..fine
            },
            11
        )
        .is_err());
    }

    proptest! {
        #[test]
        fn count_equals_number_of_records_in_the_cell(pts in prop::collection::vec((prop::collection::vec(0.0..=1.0f32, 3), 0usize..3), 1..60)) {
            let mut t = TrainCounts::new(CountConfig::default(), 3).unwrap();
            for (s, a) in &pts { t.record(s, *a); }
            for (s, a) in &pts {
                let want = pts.iter().filter(|(s2, a2)| a2 == a && t.cell(s2, *a2) == t.cell(s, *a)).count() as u32;
                prop_assert_eq!(t.count(s, *a), want);
            }
            prop_assert_eq!(t.total(), pts.len() as u64);
        }
    }
}
