//! The one home of what each `eval` command writes into a run folder and how: the file names
//! (`stages<world>.{json,csv,png}`, `sweep_<param>*`, `calibrate.*`, `deviations.*`, `cases*`,
//! `heldout.*`, `flips_<stage><world>.*`),
//! atomic writes, and charts that warn instead of failing when they cannot be drawn. Each
//! function returns the line the command prints about what it wrote.

use crate::calibrate::CalibRow;
use crate::cases::Cases;
use crate::deviations::Deviations;
use crate::plot::Chart;
use crate::stages::StageRow;
use crate::sweep::{Param, Sweep};
use anyhow::Result;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Pretty JSON, written atomically.
pub fn json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    Ok(files::write_atomic(path, &serde_json::to_vec_pretty(value)?)?)
}

/// Draw `chart` into `path`; a chart that cannot be drawn is a warning, not a failed command.
pub fn plot_or_warn(path: &Path, chart: &Chart) {
    if let Some(why) = crate::plot::try_line_chart(path, chart) {
        eprintln!("warning: plot {} not drawn: {why}", path.display());
    }
}

/// `eval stages`: `out` (default `RUN/stages<world suffix>.json`) and the CSV and PNG beside it.
pub fn stages(run: &Path, world: &crate::World, out: Option<PathBuf>, rows: &[StageRow]) -> Result<String> {
    let out = out.unwrap_or_else(|| run.join(format!("stages{}.json", world.suffix())));
    json(&out, &rows)?;
    let csv = out.with_extension("csv");
    files::write_atomic(&csv, crate::stages::csv(rows).as_bytes())?;
    let png = out.with_extension("png");
    plot_or_warn(&png, &crate::stages::chart(rows));
    let tb = crate::curves::stages(run, world, rows)?;
    Ok(format!(
        "wrote {}, {}, {} and the TensorBoard curve {}",
        out.display(),
        csv.display(),
        png.display(),
        tb.display()
    ))
}

/// `eval sweep`: `RUN/sweep_<param>.{json,csv,png}` and `RUN/sweep_<param>_activation.png`.
pub fn sweep(run: &Path, param: Param, sw: &Sweep) -> Result<String> {
    let base = run.join(format!("sweep_{}", param.name()));
    json(&base.with_extension("json"), sw)?;
    files::write_atomic(&base.with_extension("csv"), sw.csv().as_bytes())?;
    let (a, b) = sw.charts();
    plot_or_warn(&base.with_extension("png"), &a);
    let act = run.join(format!("sweep_{}_activation.png", param.name()));
    plot_or_warn(&act, &b);
    Ok(format!(
        "wrote {}.{{json,csv,png}} and {}",
        base.display(),
        act.display()
    ))
}

/// `eval calibrate`: `RUN/calibrate.{json,csv,png}`.
pub fn calibrate(run: &Path, rows: &[CalibRow]) -> Result<String> {
    json(&run.join("calibrate.json"), &rows)?;
    files::write_atomic(&run.join("calibrate.csv"), crate::calibrate::csv(rows).as_bytes())?;
    plot_or_warn(&run.join("calibrate.png"), &crate::calibrate::chart(rows));
    Ok(format!("wrote {}/calibrate.{{json,csv,png}}", run.display()))
}

/// `eval deviations`: `RUN/deviations.{json,csv}`.
pub fn deviations(run: &Path, d: &Deviations) -> Result<String> {
    json(&run.join("deviations.json"), d)?;
    files::write_atomic(&run.join("deviations.csv"), d.csv().as_bytes())?;
    Ok(format!("wrote {}/deviations.{{json,csv}}", run.display()))
}

/// `eval cases`: `RUN/cases.{json,csv}`, one Q chart per case and the variance and count charts.
pub fn cases(run: &Path, c: &Cases) -> Result<String> {
    json(&run.join("cases.json"), c)?;
    files::write_atomic(&run.join("cases.csv"), c.csv().as_bytes())?;
    for k in &c.cases {
        plot_or_warn(&run.join(format!("cases_q_{}.png", k.name)), &Cases::q_chart(k));
    }
    let (v, n) = c.uncertainty_charts();
    plot_or_warn(&run.join("cases_variance.png"), &v);
    plot_or_warn(&run.join("cases_counts.png"), &n);
    Ok(format!("wrote {}/cases.{{json,csv}} and cases_*.png", run.display()))
}

/// `eval heldout`: `out` (default `RUN/heldout.json`, the one REPORT.md reads) and the CSV and
/// Markdown beside it.
pub fn heldout(run: &Path, out: Option<PathBuf>, h: &crate::heldout::Heldout) -> Result<String> {
    let out = out.unwrap_or_else(|| run.join("heldout.json"));
    json(&out, h)?;
    files::write_atomic(&out.with_extension("csv"), h.csv().as_bytes())?;
    files::write_atomic(&out.with_extension("md"), h.markdown().as_bytes())?;
    Ok(format!("wrote {} and the .csv and .md beside it", out.display()))
}

/// `eval flips`: `RUN/flips_<stage><world>.{json,csv,md}` and one SVG per drawn episode
/// (`…_lost<key>.svg`); returns the base path (without extension) and the line to print.
pub fn flips(run: &Path, f: &crate::flips::Flips, suffix: &str, svgs: &[(u64, String)]) -> Result<String> {
    let base = run.join(format!("flips_{}{suffix}", f.stage));
    json(&base.with_extension("json"), f)?;
    files::write_atomic(&base.with_extension("csv"), f.csv().as_bytes())?;
    files::write_atomic(&base.with_extension("md"), f.markdown().as_bytes())?;
    let mut drawn = Vec::new();
    for (key, svg) in svgs {
        let p = PathBuf::from(format!("{}_lost{key}.svg", base.display()));
        files::write_atomic(&p, svg.as_bytes())?;
        drawn.push(p.display().to_string());
    }
    Ok(format!(
        "wrote {}.{{json,csv,md}}{}",
        base.display(),
        if drawn.is_empty() {
            String::new()
        } else {
            format!(" and {}", drawn.join(", "))
        }
    ))
}
