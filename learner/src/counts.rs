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
}

impl Default for CountConfig {
    fn default() -> Self {
        CountConfig { bins: 20, radius: 0 }
    }
}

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

    /// The cell of `(s, a)`.
    pub fn cell(&self, s: &[f32], a: usize) -> Cell {
        let mut c = [0f32; CELL_DIMS];
        let b = self.cfg.bins as f32;
        for (k, &v) in s.iter().take(self.obs_dim).enumerate() {
            c[k] = ((v.clamp(0.0, 1.0) * b).floor()).min(b - 1.0);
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

    /// Compact binary form (checkpoints, the broadcast to actors): magic, version, config, obs_dim,
    /// total, cell count, then (the obs_dim + 1 used coordinates as u16, count u32) per cell, CRC-32.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(32 + self.cells() * (2 * (self.obs_dim + 1) + 4));
        b.extend_from_slice(b"UBRLCNT1");
        b.extend_from_slice(&self.cfg.bins.to_le_bytes());
        b.extend_from_slice(&self.cfg.radius.to_le_bytes());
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
        if b.len() < 40 || &b[..8] != b"UBRLCNT1" {
            return Err(bad("not a count table (bad magic or too short)".into()));
        }
        let (body, tail) = b.split_at(b.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(tail.try_into().unwrap()) {
            return Err(bad("checksum mismatch".into()));
        }
        let u32_at = |o: usize| u32::from_le_bytes(body[o..o + 4].try_into().unwrap());
        let u64_at = |o: usize| u64::from_le_bytes(body[o..o + 8].try_into().unwrap());
        let cfg = CountConfig {
            bins: u32_at(8),
            radius: u32_at(12),
        };
        let obs_dim = u32_at(16) as usize;
        let mut t = TrainCounts::new(cfg, obs_dim).map_err(|e| bad(e.to_string()))?;
        t.total = u64_at(20);
        let n = u64_at(28) as usize;
        let rec = 2 * (obs_dim + 1) + 4;
        if body.len() != 36 + n.saturating_mul(rec) {
            return Err(bad(format!("length {} does not match {n} cells", b.len())));
        }
        for i in 0..n {
            let o = 36 + i * rec;
            let mut c = [0u16; CELL_DIMS];
            for (k, v) in c.iter_mut().take(obs_dim).enumerate() {
                *v = u16::from_le_bytes(body[o + 2 * k..o + 2 * k + 2].try_into().unwrap());
            }
            let a = o + 2 * obs_dim;
            c[CELL_DIMS - 1] = u16::from_le_bytes(body[a..a + 2].try_into().unwrap());
            if c.iter().take(obs_dim).any(|&v| v >= cfg.bins as u16) {
                return Err(bad(format!("cell {i} lies outside the {} bins", cfg.bins)));
            }
            t.cells.insert(c, u32_at(a + 2));
        }
        if t.cells.len() != n {
            return Err(bad("duplicate cells".into()));
        }
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn counts_cells_not_samples() {
        let mut t = TrainCounts::new(CountConfig { bins: 10, radius: 0 }, 4).unwrap();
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
            cfg: CountConfig { bins: 10, radius: 1 },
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
            let mut t = TrainCounts::new(CountConfig { bins: 10, radius }, 3).unwrap();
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

    #[test]
    fn round_trip_and_corruption() {
        let mut t = TrainCounts::new(CountConfig::default(), 16).unwrap();
        for i in 0..200 {
            let s: Vec<f32> = (0..16).map(|k| ((i * 7 + k * 3) % 10) as f32 / 10.0).collect();
            t.record(&s, i % 8);
        }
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
        assert!(TrainCounts::new(CountConfig { bins: 0, radius: 0 }, 16).is_err());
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
