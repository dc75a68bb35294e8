//! A stage checkpoint, the one home of what it is: its folder name, which folders of a run are
//! stages (those with a `meta.json`, written last), writing one, and loading one back with every
//! file checked.

use crate::config::RunConfig;
use crate::counts::{CountWhat, KeySet, TrainCounts};
use crate::net::Ensemble;
use serde::{Deserialize, Serialize};
use sim::Config;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error(transparent)]
    Write(files::FileError),
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    #[error("no stage checkpoints under {}", .0.display())]
    NoStages(PathBuf),
}

/// Metadata written next to every stage's tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageMeta {
    pub frames: u64,
    pub updates: u64,
    pub episodes: u64,
    pub wall_time_s: f64,
    pub run: RunConfig,
    pub scenario: Config,
    pub code_version: String,
    pub recent_success_rate: f64,
    pub count_cells: usize,
    pub count_memory_bytes: usize,
    /// Updates this stage is short of `updates_due(frames)` (the distributed learner after a
    /// restart: batches the dead learner drew were never applied); 0 when exact. Absent in older
    /// checkpoints.
    #[serde(default)]
    pub update_shortfall: u64,
}

/// Folder of the stage at `frames`.
pub fn stage_dir(run_dir: &Path, frames: u64) -> PathBuf {
    run_dir.join("stages").join(format!("{frames:08}"))
}

/// The stage folders of a run that hold a `meta.json`, in order of frames.
pub fn stage_dirs(run_dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(run_dir.join("stages"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("meta.json").is_file())
        .collect();
    v.sort();
    v
}

/// [`stage_dirs`], where none is an error that says where it looked (for commands that read stages).
pub fn require_stage_dirs(run_dir: &Path) -> Result<Vec<PathBuf>, StageError> {
    let v = stage_dirs(run_dir);
    if v.is_empty() {
        return Err(StageError::NoStages(run_dir.join("stages")));
    }
    Ok(v)
}

/// Write one stage: tensors, counts (and the counted keys), then `meta.json` last (its presence
/// marks a complete stage).
pub fn write_stage(
    dir: &Path,
    net: &Ensemble,
    counts: &TrainCounts,
    counted: &KeySet,
    meta: &StageMeta,
) -> Result<(), StageError> {
    let write = |p: PathBuf, bytes: &[u8]| files::write_atomic(&p, bytes).map_err(StageError::Write);
    net.save(&dir.join("ensemble.safetensors"))?;
    write(dir.join("counts.bin"), &counts.to_bytes())?;
    if counts.config().count == CountWhat::Samples {
        write(dir.join(COUNTED_FILE), &counted.to_bytes())?;
    }
    write(
        dir.join("meta.json"),
        &serde_json::to_vec_pretty(meta).expect("meta serialises"),
    )
}
/// `count = "samples"`: the replay keys already counted, next to `counts.bin`.
pub const COUNTED_FILE: &str = "counted.bin";

/// A stage checkpoint loaded back: the ensemble, the counts and the metadata.
pub struct Stage {
    pub meta: StageMeta,
    pub net: Ensemble,
    pub counts: TrainCounts,
    /// The counted replay keys (`count = "samples"`; empty otherwise).
    pub counted: KeySet,
}

impl Stage {
    /// The stage's `meta.json` alone.
    pub fn load_meta(dir: &Path) -> Result<StageMeta, String> {
        let meta_path = dir.join("meta.json");
        serde_json::from_slice(
            &std::fs::read(&meta_path).map_err(|e| format!("cannot read {}: {e}", meta_path.display()))?,
        )
        .map_err(|e| format!("corrupt {}: {e}", meta_path.display()))
    }

    pub fn load(dir: &Path) -> Result<Stage, String> {
        let meta = Stage::load_meta(dir)?;
        let net_cfg = meta.run.net_config(&meta.scenario);
        let net = Ensemble::load(net_cfg, meta.run.train, meta.updates, &dir.join("ensemble.safetensors"))
            .map_err(|e| e.to_string())?;
        let cpath = dir.join("counts.bin");
        let counts = TrainCounts::from_bytes(
            &std::fs::read(&cpath).map_err(|e| format!("cannot read {}: {e}", cpath.display()))?,
        )
        .map_err(|e| format!("{}: {e}", cpath.display()))?
        .with_count(meta.run.counts.count);
        let counted = if counts.config().count == CountWhat::Samples {
            let kpath = dir.join(COUNTED_FILE);
            KeySet::from_bytes(&std::fs::read(&kpath).map_err(|e| format!("cannot read {}: {e}", kpath.display()))?)
                .map_err(|e| format!("{}: {e}", kpath.display()))?
        } else {
            KeySet::default()
        };
        Ok(Stage {
            meta,
            net,
            counts,
            counted,
        })
    }
}
