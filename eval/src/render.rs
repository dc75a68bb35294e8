//! `eval render`: one episode as an SVG strip: snapshots of the junction (road, vehicles, the lattice
//! candidates, the chosen trajectory), then per decision which branch acted and the ensemble variance
//! (the paper's example-case figure).

use algo::policy::decide_at;
use algo::stage::Stage;
use algo::ubrl::{drl_action, mean_var, UbrlParams};
use anyhow::{Context, Result};
use serde::Serialize;
use std::fmt::Write as _;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum RenderPolicy {
    Baseline,
    Drl,
    Ubrl,
}

#[derive(Clone, Debug, Serialize)]
pub struct Vehicle {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
    pub ignores_ego: bool,
}

/// Everything drawn for one decision.
#[derive(Clone, Debug, Serialize)]
pub struct Frame {
    pub step: u32,
    pub time_s: f64,
    pub ego: Vehicle,
    pub npcs: Vec<Vehicle>,
    /// Sampled (x, y) of every candidate, and whether the planner's check predicts a collision.
    pub candidates: Vec<(Vec<(f64, f64)>, bool)>,
    pub action: usize,
    pub baseline_action: usize,
    /// The RL branch chose the action (DRL: always; baseline: never).
    pub rl: bool,
    /// Why UBRL fell back to the baseline, if it did.
    pub fallback: Option<String>,
    /// Variance across heads of Q(s, a_rb) and of Q(s, chosen action).
    pub var_rb: f32,
    pub var_chosen: f32,
}

#[derive(Clone, Debug, Serialize)]
pub struct Rendered {
    pub seed: u64,
    pub policy: RenderPolicy,
    pub stage: String,
    pub outcome: String,
    pub frames: Vec<Frame>,
}

fn vehicle(x: f64, y: f64, yaw: f64, length: f64, width: f64, ignores_ego: bool) -> Vehicle {
    Vehicle {
        x,
        y,
        yaw,
        length,
        width,
        ignores_ego,
    }
}

/// The scene at `ep`'s current decision with `plan` (its lattice) and `action` chosen; no Q-values.
fn scene(ep: &sim::Episode, cfg: &sim::Config, plan: &sim::planner::PlanSet, action: usize) -> Frame {
    let w = &ep.world;
    Frame {
        step: ep.steps,
        time_s: w.time,
        ego: vehicle(w.ego.x, w.ego.y, w.ego.yaw, cfg.ego.length, cfg.ego.width, false),
        npcs: w
            .npcs
            .iter()
            .map(|n| vehicle(n.x, n.y, n.yaw, n.length, n.width, n.driver.ignores_ego))
            .collect(),
        candidates: plan
            .candidates
            .iter()
            .map(|c| (c.traj.points.iter().map(|p| (p.x, p.y)).collect(), c.collides))
            .collect(),
        action,
        baseline_action: plan.baseline_action,
        rl: false,
        fallback: None,
        var_rb: 0.0,
        var_chosen: 0.0,
    }
}

/// One SVG picture of an episode's current state (roads, vehicles, every candidate, the
/// baseline's choice): what the Python environment's `render()` returns.
pub fn scene_svg(ep: &mut sim::Episode, map: &sim::map::Map) -> String {
    let plan = ep.plan().clone();
    let cfg = ep.cfg().clone();
    let f = scene(ep, &cfg, &plan, plan.baseline_action);
    let mut s = String::new();
    let (w, h) = (PW + 2.0 * GAP, PH + 38.0 + 2.0 * GAP);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    panel(&mut s, &f, map, GAP, GAP);
    s.push_str("</svg>\n");
    s
}

/// Drive episode `seed` (used as is) of the stage's own world with `policy` and record every decision.
pub fn record(
    stage: &Stage,
    stage_name: &str,
    seed: u64,
    policy: RenderPolicy,
    params: UbrlParams,
) -> Result<Rendered> {
    let sc = sim::Scenario::new(stage.meta.scenario.clone());
    record_in(&sc, stage, stage_name, seed, policy, params)
}

/// [`record`] in scenario `sc` (a held-out world: `eval flips` draws its lost episodes).
pub fn record_in(
    sc: &sim::Scenario,
    stage: &Stage,
    stage_name: &str,
    seed: u64,
    policy: RenderPolicy,
    params: UbrlParams,
) -> Result<Rendered> {
    let cfg = sc.cfg.clone();
    let mut ep = sc.episode(seed);
    let mut frames = Vec::new();
    let mut obs = Vec::new();
    loop {
        let plan = ep.plan().clone();
        ep.observation(&mut obs);
        let q = stage
            .net
            .q(&obs)
            .map_err(|e| anyhow::anyhow!("{e}"))
            .context("ensemble forward")?;
        let a_rb = plan.baseline_action;
        let (action, rl, fallback) = match policy {
            RenderPolicy::Baseline => (a_rb, false, None),
            RenderPolicy::Drl => (drl_action(&q), true, None),
            RenderPolicy::Ubrl => {
                let d = decide_at(&plan, &q, &obs, &stage.counts, &params);
                (d.action, d.used_rl(), d.fallback.map(|f| format!("{f:?}")))
            }
        };
        let mut f = scene(&ep, &cfg, &plan, action);
        (f.rl, f.fallback) = (rl, fallback);
        (f.var_rb, f.var_chosen) = (mean_var(&q, a_rb).1, mean_var(&q, action).1);
        frames.push(f);
        let info = ep.step(action).map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Some(o) = info.outcome {
            return Ok(Rendered {
                seed,
                policy,
                stage: stage_name.to_string(),
                outcome: format!("{o:?}").to_lowercase(),
                frames,
            });
        }
    }
}

/// World window drawn in every snapshot (metres) and its scale (pixels per metre).
const X0: f64 = -40.0;
const X1: f64 = 40.0;
const Y0: f64 = -32.0;
const Y1: f64 = 14.0;
const K: f64 = 4.0;
const PW: f64 = (X1 - X0) * K;
const PH: f64 = (Y1 - Y0) * K;
const COLS: usize = 3;
const SNAPSHOTS: usize = 6;

fn px(x: f64, y: f64) -> (f64, f64) {
    ((x - X0) * K, (Y1 - y) * K)
}

fn poly_box(s: &mut String, v: &Vehicle, fill: &str, ox: f64, oy: f64) {
    // Vehicles outside the window would spill over the neighbouring panels.
    if !((X0 + 2.0..=X1 - 2.0).contains(&v.x) && (Y0 + 2.0..=Y1 - 2.0).contains(&v.y)) {
        return;
    }
    let (c, sn) = (v.yaw.cos(), v.yaw.sin());
    let (hl, hw) = (v.length / 2.0, v.width / 2.0);
    let pts: Vec<String> = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)]
        .iter()
        .map(|&(a, b)| {
            let (x, y) = px(v.x + a * c - b * sn, v.y + a * sn + b * c);
            format!("{:.1},{:.1}", x + ox, y + oy)
        })
        .collect();
    let _ = writeln!(
        s,
        r#"<polygon points="{}" fill="{fill}" stroke="black" stroke-width="0.8"/>"#,
        pts.join(" ")
    );
}

fn polyline(s: &mut String, pts: &[(f64, f64)], ox: f64, oy: f64, style: &str) {
    let p: Vec<String> = pts
        .iter()
        .filter(|&&(x, y)| (X0..=X1).contains(&x) && (Y0..=Y1).contains(&y))
        .map(|&(x, y)| {
            let (a, b) = px(x, y);
            format!("{:.1},{:.1}", a + ox, b + oy)
        })
        .collect();
    if p.len() >= 2 {
        let _ = writeln!(s, r#"<polyline points="{}" fill="none" {style}/>"#, p.join(" "));
    }
}

/// The SVG document for a recorded episode; `map` supplies the road geometry.
pub fn svg(r: &Rendered, map: &sim::map::Map) -> String {
    let n = r.frames.len();
    let picks: Vec<usize> = if n <= SNAPSHOTS {
        (0..n).collect()
    } else {
        (0..SNAPSHOTS).map(|i| i * (n - 1) / (SNAPSHOTS - 1)).collect()
    };
    let rows = picks.len().div_ceil(COLS);
    let top = 30.0;
    let width = COLS as f64 * (PW + GAP) + GAP;
    let strip_y = top + rows as f64 * (PH + 38.0 + GAP);
    let height = strip_y + 40.0 + VAR_H + 50.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0}" height="{height:.0}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{GAP}" y="20" font-size="15">seed {} · policy {:?} · stage {} · outcome {} · {} decisions</text>"#,
        r.seed, r.policy, r.stage, r.outcome, n
    );
    for (k, &i) in picks.iter().enumerate() {
        let ox = GAP + (k % COLS) as f64 * (PW + GAP);
        let oy = top + (k / COLS) as f64 * (PH + 38.0 + GAP);
        panel(&mut s, &r.frames[i], map, ox, oy);
    }
    strips(&mut s, r, width, strip_y);
    s.push_str("</svg>\n");
    s
}

/// Margin between panels.
const GAP: f64 = 10.0;
/// Height of the variance plot.
const VAR_H: f64 = 120.0;

/// One snapshot: the roads, every candidate (red where it collides), the baseline's and the
/// chosen trajectory, the vehicles, and a caption, with its top-left corner at (ox, oy).
fn panel(s: &mut String, f: &Frame, map: &sim::map::Map, ox: f64, oy: f64) {
    let w = map.lane_width;
    let _ = writeln!(
        s,
        r##"<rect x="{ox:.1}" y="{oy:.1}" width="{PW:.0}" height="{PH:.0}" fill="#e8f0e0" stroke="#888"/>"##
    );
    // Road surface: the main road and the stem, then lane centre lines of every route.
    let (rx, ry) = px(X0, w);
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="{PW:.0}" height="{:.1}" fill="#bbb"/>"##,
        rx + ox,
        ry + oy,
        2.0 * w * K
    );
    let (sx, sy) = px(-w, -w);
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#bbb"/>"##,
        sx + ox,
        sy + oy,
        2.0 * w * K,
        (-w - Y0) * K
    );
    let sample = |p: &sim::path::Path| -> Vec<(f64, f64)> {
        let len = p.length();
        (0..=(len as usize))
            .map(|d| {
                let q = p.pose(d as f64);
                (q.x, q.y)
            })
            .collect()
    };
    for route in &map.routes {
        polyline(
            s,
            &sample(&route.path),
            ox,
            oy,
            r##"stroke="#fff" stroke-width="1" stroke-dasharray="4 4""##,
        );
    }
    polyline(
        s,
        &sample(&map.ego_path),
        ox,
        oy,
        r##"stroke="#68a" stroke-width="1" stroke-dasharray="2 3""##,
    );
    for (j, (pts, collides)) in f.candidates.iter().enumerate() {
        if j == f.action {
            continue;
        }
        let color = if *collides { "#d66" } else { "#777" };
        polyline(s, pts, ox, oy, &format!(r#"stroke="{color}" stroke-width="1""#));
    }
    if f.action != f.baseline_action {
        polyline(
            s,
            &f.candidates[f.baseline_action].0,
            ox,
            oy,
            r##"stroke="#36c" stroke-width="2" stroke-dasharray="5 3""##,
        );
    }
    let chosen = if f.rl { "#e80" } else { "#36c" };
    polyline(
        s,
        &f.candidates[f.action].0,
        ox,
        oy,
        &format!(r#"stroke="{chosen}" stroke-width="3""#),
    );
    for v in &f.npcs {
        poly_box(s, v, if v.ignores_ego { "#c33" } else { "#eee" }, ox, oy);
    }
    poly_box(s, &f.ego, "#36c", ox, oy);
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}">decision {} · t = {:.1} s · action {} ({})</text><text x="{:.1}" y="{:.1}">a_rb = {} · var Q(s, a_rb) = {:.4}{}</text>"#,
        ox,
        oy + PH + 14.0,
        f.step,
        f.time_s,
        f.action,
        if f.rl { "RL" } else { "baseline" },
        ox,
        oy + PH + 28.0,
        f.baseline_action,
        f.var_rb,
        f.fallback
            .as_deref()
            .map(|x| format!(" · fallback: {x}"))
            .unwrap_or_default()
    );
}

/// Below the panels: which branch acted at every decision, and the ensemble variance per decision.
fn strips(s: &mut String, r: &Rendered, width: f64, strip_y: f64) {
    let (gap, var_h, n) = (GAP, VAR_H, r.frames.len());
    // Which branch acted at every decision.
    let cw = (width - 2.0 * gap) / n.max(1) as f64;
    let _ = writeln!(
        s,
        r#"<text x="{gap}" y="{:.1}">branch per decision: blue = baseline action, orange = RL action</text>"#,
        strip_y - 4.0
    );
    for (i, f) in r.frames.iter().enumerate() {
        let _ = writeln!(
            s,
            r#"<rect x="{:.2}" y="{strip_y:.1}" width="{:.2}" height="16" fill="{}"/>"#,
            gap + i as f64 * cw,
            cw.max(0.5),
            if f.rl { "#e80" } else { "#36c" }
        );
    }
    // Ensemble variance of Q(s, a_rb) per decision.
    let vy = strip_y + 40.0;
    let vmax = r
        .frames
        .iter()
        .map(|f| f.var_rb.max(f.var_chosen))
        .fold(1e-6f32, f32::max) as f64;
    let _ = writeln!(
        s,
        r##"<rect x="{gap}" y="{vy:.1}" width="{:.1}" height="{var_h}" fill="none" stroke="#888"/>"##,
        width - 2.0 * gap
    );
    let line = |sel: &dyn Fn(&Frame) -> f32| -> String {
        r.frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                format!(
                    "{:.1},{:.1}",
                    gap + (i as f64 + 0.5) * cw,
                    vy + var_h - var_h * (sel(f) as f64 / vmax)
                )
            })
            .collect::<Vec<_>>()
            .join(" ")
    };
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#36c" stroke-width="1.5"/>"##,
        line(&|f| f.var_rb)
    );
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#e80" stroke-width="1.5"/>"##,
        line(&|f| f.var_chosen)
    );
    let _ = writeln!(
        s,
        r#"<text x="{gap}" y="{:.1}">ensemble variance per decision (top = {vmax:.4}): blue Q(s, a_rb), orange Q(s, chosen action); vehicles: red ignores the ego, white yields</text>"#,
        vy + var_h + 18.0
    );
}
