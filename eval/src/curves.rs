//! `eval stages` as a TensorBoard curve (`RUN/tb/eval`), so TensorBoard shows the paper's figure
//! beside the training curves: one point per stage at its frame count. Each world gets its own
//! file (`…ubrl-eval`, `…ubrl-eval_open`, …), replaced whenever that world is evaluated again.
//!
//! Tags (prefix `eval` for the trained world, `eval_<world>` otherwise): `success/baseline`,
//! `success/drl`, `success/ubrl`, `drl_activation` (share of UBRL's decisions taken by the RL
//! branch), `ubrl_minus_baseline` and `ubrl_minus_baseline_lo95` (paired difference and its
//! one-sided 95% lower bound), `drl_minus_baseline`.

use crate::stages::StageRow;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use tfevents::EventWriter;

/// Write the curve of `rows` (stages that could not be evaluated are skipped). Returns the file.
pub fn stages(run: &Path, world: &crate::World, rows: &[StageRow]) -> Result<PathBuf> {
    let dir = algo::curves::tb_dir(run, "eval");
    let name = format!("ubrl-eval{}", world.suffix());
    // Earlier curves of this world: the new one replaces them.
    for old in tfevents::event_files(&dir) {
        if old.to_string_lossy().ends_with(&format!(".{name}")) {
            std::fs::remove_file(&old).with_context(|| format!("removing {}", old.display()))?;
        }
    }
    let mut w = EventWriter::create(&dir, &name)?;
    let prefix = format!("eval{}", world.suffix());
    let tag = |t: &str| format!("{prefix}/{t}");
    let mut rows: Vec<&StageRow> = rows.iter().filter(|r| r.error.is_none()).collect();
    rows.sort_by_key(|r| r.frames);
    for r in rows {
        let mut v = vec![(tag("success/baseline"), r.baseline.success.rate)];
        if let (Some(d), Some(u)) = (&r.drl, &r.ubrl) {
            v.push((tag("success/drl"), d.success.rate));
            v.push((tag("success/ubrl"), u.success.rate));
        }
        if let Some(a) = r.ubrl_rl_share {
            v.push((tag("drl_activation"), a));
        }
        if let Some(d) = r.ubrl_vs_baseline {
            v.push((tag("ubrl_minus_baseline"), d.diff));
            v.push((tag("ubrl_minus_baseline_lo95"), d.lo95_one_sided));
        }
        if let Some(d) = r.drl_vs_baseline {
            v.push((tag("drl_minus_baseline"), d.diff));
        }
        let v: Vec<(&str, f64)> = v.iter().map(|(t, x)| (t.as_str(), *x)).collect();
        w.scalars(r.frames, &v)?;
    }
    w.flush()?;
    Ok(w.path().to_path_buf())
}
