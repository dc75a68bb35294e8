//! `ubrl._ubrl`: the native half of the Python package. It wraps the Rust simulator, baseline,
//! oracle, case library and stage checkpoints (the only implementation; nothing is re-written in
//! Python). Arrays cross as little-endian bytes that `ubrl/__init__.py` views with numpy, so this
//! module needs no numpy headers; batched stepping releases the GIL and runs on rayon.

use pyo3::exceptions::{PyIndexError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use rayon::prelude::*;
use std::path::Path;

/// An error and its sources, as the Rust binaries print it.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        s = format!("{s}: {c}");
        src = c.source();
    }
    s
}

fn value_error(e: &dyn std::error::Error) -> PyErr {
    PyValueError::new_err(chain(e))
}

fn f32s(b: &[u8]) -> PyResult<Vec<f32>> {
    if !b.len().is_multiple_of(4) {
        return Err(PyValueError::new_err(format!(
            "{} bytes are not a whole number of f32s",
            b.len()
        )));
    }
    let v: Vec<f32> = b
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    // A NaN or an infinity would come back as NaN Q-values or a meaningless count: refuse it.
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "observation value {i} is {x}: observations must be finite"
        )));
    }
    Ok(v)
}

fn f32_bytes<'py>(py: Python<'py>, v: &[f32]) -> Bound<'py, PyBytes> {
    let raw: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    PyBytes::new(py, &raw)
}

/// Outcomes in the order of their codes (1, 2, 3, 4) in batched results.
const OUTCOMES: [sim::Outcome; 4] = [
    sim::Outcome::Success,
    sim::Outcome::Collision,
    sim::Outcome::Stuck,
    sim::Outcome::Timeout,
];

fn outcome_code(o: sim::Outcome) -> u8 {
    OUTCOMES.iter().position(|&x| x == o).expect("every outcome is listed") as u8 + 1
}

fn outcome_name(o: sim::Outcome) -> &'static str {
    match o {
        sim::Outcome::Success => "success",
        sim::Outcome::Collision => "collision",
        sim::Outcome::Stuck => "stuck",
        sim::Outcome::Timeout => "timeout",
    }
}

/// TOML has no null: a `None` field (as a config's own JSON writes it) means "absent".
fn drop_nulls(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|_, x| !x.is_null());
            m.values_mut().for_each(drop_nulls);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(drop_nulls),
        _ => {}
    }
}

/// A validated scenario config: open traffic or the case library.
#[pyclass(module = "ubrl._ubrl", frozen)]
struct Scenario {
    sc: sim::Scenario,
}

#[pymethods]
impl Scenario {
    /// From a TOML file (`path`, which may name a library file beside it), TOML text, or JSON
    /// text with the same fields (a Python dict); built-in defaults when none is given. Refused
    /// with the same message the Rust binaries print.
    #[new]
    #[pyo3(signature = (path=None, toml_text=None, json_text=None))]
    fn new(path: Option<&str>, toml_text: Option<&str>, json_text: Option<&str>) -> PyResult<Scenario> {
        let cfg = match (path, toml_text, json_text) {
            (Some(p), None, None) => files::load_scenario(Path::new(p)).map_err(|e| value_error(&e))?,
            (None, Some(t), None) => sim::Config::from_toml(t).map_err(|e| value_error(&e))?,
            (None, None, Some(j)) => {
                let mut v: serde_json::Value =
                    serde_json::from_str(j).map_err(|e| PyValueError::new_err(format!("config is not JSON: {e}")))?;
                drop_nulls(&mut v);
                let v: toml::Value = serde_json::from_value(v)
                    .map_err(|e| PyValueError::new_err(format!("config is not a table of TOML values: {e}")))?;
                let t = toml::to_string(&v).map_err(|e| PyValueError::new_err(format!("config: {e}")))?;
                sim::Config::from_toml(&t).map_err(|e| value_error(&e))?
            }
            (None, None, None) => sim::Config::default(),
            _ => return Err(PyValueError::new_err("give at most one of path, toml_text, json_text")),
        };
        Ok(Scenario {
            sc: sim::Scenario::new(cfg),
        })
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.sc.cfg.obs_dim()
    }

    #[getter]
    fn n_actions(&self) -> usize {
        self.sc.cfg.n_actions()
    }

    /// Cases in the library (0 in open traffic).
    #[getter]
    fn n_cases(&self) -> usize {
        self.sc.n_cases()
    }

    /// Seconds of simulated time per decision.
    #[getter]
    fn decision_dt(&self) -> f64 {
        self.sc.cfg.sim.decision_dt
    }

    /// The key of episode `i` of an evaluation with base seed `base` (what `eval --seed base` runs).
    fn episode_key(&self, base: u64, i: u64) -> u64 {
        self.sc.episode_key(base, i)
    }

    /// The config as JSON (every field, defaults filled in).
    fn config_json(&self) -> String {
        serde_json::to_string(&*self.sc.cfg).expect("configs serialise")
    }
}

/// One episode, stepped from Python.
#[pyclass(module = "ubrl._ubrl")]
struct Env {
    sc: sim::Scenario,
    ep: sim::Episode,
    obs: Vec<f32>,
}

#[pymethods]
impl Env {
    #[new]
    fn new(scenario: &Scenario) -> Env {
        let sc = scenario.sc.clone();
        let ep = sc.episode(0);
        Env {
            sc,
            ep,
            obs: Vec::new(),
        }
    }

    /// Start episode `key` (a seed in open traffic, a case index in the case world); its first
    /// observation as f32 bytes.
    fn reset<'py>(&mut self, py: Python<'py>, key: u64) -> Bound<'py, PyBytes> {
        self.ep = self.sc.episode(key);
        self.observation(py)
    }

    fn observation<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyBytes> {
        self.ep.observation(&mut self.obs);
        f32_bytes(py, &self.obs)
    }

    /// One decision: (observation bytes, reward, outcome or None).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: usize,
    ) -> PyResult<(Bound<'py, PyBytes>, f32, Option<&'static str>)> {
        let info = self.ep.step(action).map_err(|e| match e {
            sim::EpisodeError::UnknownAction { .. } => PyIndexError::new_err(e.to_string()),
            _ => PyRuntimeError::new_err(e.to_string()),
        })?;
        Ok((self.observation(py), info.reward, info.outcome.map(outcome_name)))
    }

    fn baseline_action(&mut self) -> usize {
        self.ep.baseline_action()
    }

    fn oracle_action(&mut self) -> usize {
        self.ep.oracle_action()
    }

    /// Every candidate's planner cost and whether the baseline's check predicts a collision.
    fn candidates(&mut self) -> (Vec<f64>, Vec<bool>) {
        let p = self.ep.plan();
        (
            p.candidates.iter().map(|c| c.cost).collect(),
            p.candidates.iter().map(|c| c.collides).collect(),
        )
    }

    #[getter]
    fn key(&self) -> u64 {
        self.ep.seed
    }

    #[getter]
    fn steps(&self) -> u32 {
        self.ep.steps
    }

    /// Fingerprint of every state visited (the `hash` `eval` records per episode).
    #[getter]
    fn state_hash(&self) -> u64 {
        self.ep.hash()
    }

    #[getter]
    fn outcome(&self) -> Option<&'static str> {
        self.ep.outcome().map(outcome_name)
    }

    #[getter]
    fn time_s(&self) -> f64 {
        self.ep.world.time
    }

    /// The baseline alone on a copy of this episode from its current state: (outcome, decisions).
    fn baseline_rollout(&self) -> (&'static str, u32) {
        let mut ep = self.ep.clone();
        if let Some(o) = ep.outcome() {
            return (outcome_name(o), ep.steps);
        }
        loop {
            let a = ep.baseline_action();
            if let Some(o) = ep.step(a).expect("the baseline's action is valid").outcome {
                return (outcome_name(o), ep.steps);
            }
        }
    }

    /// The current scene as an SVG document (roads, vehicles, every candidate, the baseline's choice).
    fn svg(&mut self) -> String {
        eval::render::scene_svg(&mut self.ep, &self.sc.map)
    }
}

/// One slot of a [`VecEnv`]: its episode and where it is in its own sequence of episodes.
struct Slot {
    ep: sim::Episode,
    base: u64,
    index: u64,
}

/// What one batched step reports per slot.
#[derive(Default)]
struct SlotStep {
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    reward: f32,
    outcome: Option<sim::Outcome>,
    steps: u32,
    hash: u64,
}

/// n episodes stepped together (the GIL released, slots in parallel); a finished slot starts its
/// next episode (`episode_key(base, i + 1)`) in the same call.
#[pyclass(module = "ubrl._ubrl")]
struct VecEnv {
    sc: sim::Scenario,
    slots: Vec<Slot>,
}

impl VecEnv {
    fn observations(&self) -> Vec<f32> {
        let d = self.sc.cfg.obs_dim();
        let mut out = vec![0f32; d * self.slots.len()];
        out.par_chunks_mut(d).zip(&self.slots).for_each(|(o, s)| {
            let mut v = Vec::with_capacity(d);
            s.ep.observation(&mut v);
            o.copy_from_slice(&v);
        });
        out
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    fn new(scenario: &Scenario, n: usize) -> PyResult<VecEnv> {
        if n == 0 || n > 1 << 16 {
            return Err(PyValueError::new_err(format!("n must be in 1..=65536, got {n}")));
        }
        let sc = scenario.sc.clone();
        let slots = (0..n)
            .map(|i| Slot {
                ep: sc.episode(sc.episode_key(i as u64, 0)),
                base: i as u64,
                index: 0,
            })
            .collect();
        Ok(VecEnv { sc, slots })
    }

    #[getter]
    fn n(&self) -> usize {
        self.slots.len()
    }

    /// Start every slot's sequence: slot k runs `episode_key(bases[k], 0)`, then `…(bases[k], 1)`, …
    fn reset<'py>(&mut self, py: Python<'py>, bases: Vec<u64>) -> PyResult<Bound<'py, PyBytes>> {
        if bases.len() != self.slots.len() {
            return Err(PyValueError::new_err(format!(
                "{} seeds for {} slots",
                bases.len(),
                self.slots.len()
            )));
        }
        for (s, b) in self.slots.iter_mut().zip(bases) {
            *s = Slot {
                ep: self.sc.episode(self.sc.episode_key(b, 0)),
                base: b,
                index: 0,
            };
        }
        let obs = py.detach(|| self.observations());
        Ok(f32_bytes(py, &obs))
    }

    /// Each slot's baseline action at its current state (u8 bytes).
    fn baseline_actions<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let a: Vec<u8> = py.detach(|| {
            self.slots
                .par_iter_mut()
                .map(|s| s.ep.baseline_action() as u8)
                .collect()
        });
        PyBytes::new(py, &a)
    }

    /// Each slot's oracle action (u8 bytes).
    fn oracle_actions<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let a: Vec<u8> = py.detach(|| self.slots.par_iter_mut().map(|s| s.ep.oracle_action() as u8).collect());
        PyBytes::new(py, &a)
    }

    /// One decision in every slot (`actions`: one u8 per slot). Returns, all as little-endian
    /// bytes: observations (of the next episode where one ended, f32), rewards (f32), outcome
    /// codes (u8: 0 none, then [`OUTCOMES`] from 1), final observations (f32, zeros where nothing
    /// ended), the ended episodes' decision counts (u32) and state hashes (u64; 0 where nothing
    /// ended), and each slot's current episode key (u64).
    fn step<'py>(&mut self, py: Python<'py>, actions: &[u8]) -> PyResult<[Bound<'py, PyBytes>; 7]> {
        let n_actions = self.sc.cfg.n_actions();
        if actions.len() != self.slots.len() {
            return Err(PyValueError::new_err(format!(
                "{} actions for {} slots",
                actions.len(),
                self.slots.len()
            )));
        }
        if let Some(a) = actions.iter().find(|&&a| a as usize >= n_actions) {
            return Err(PyIndexError::new_err(format!(
                "action {a} is not one of the {n_actions} actions"
            )));
        }
        let sc = &self.sc;
        let out: Vec<SlotStep> = py.detach(|| {
            self.slots
                .par_iter_mut()
                .zip(actions)
                .map(|(s, &a)| {
                    let info =
                        s.ep.step(a as usize)
                            .expect("actions checked, episodes never left finished");
                    let mut r = SlotStep {
                        reward: info.reward,
                        outcome: info.outcome,
                        ..Default::default()
                    };
                    if info.outcome.is_some() {
                        s.ep.observation(&mut r.final_obs);
                        (r.steps, r.hash) = (s.ep.steps, s.ep.hash());
                        s.index += 1;
                        s.ep = sc.episode(sc.episode_key(s.base, s.index));
                    }
                    s.ep.observation(&mut r.obs);
                    r
                })
                .collect()
        });
        let d = self.sc.cfg.obs_dim();
        let obs: Vec<f32> = out.iter().flat_map(|r| r.obs.iter().copied()).collect();
        let fin: Vec<f32> = out
            .iter()
            .flat_map(|r| {
                if r.final_obs.is_empty() {
                    vec![0.0; d]
                } else {
                    r.final_obs.clone()
                }
            })
            .collect();
        let rewards: Vec<f32> = out.iter().map(|r| r.reward).collect();
        let codes: Vec<u8> = out.iter().map(|r| r.outcome.map_or(0, outcome_code)).collect();
        let steps: Vec<u8> = out.iter().flat_map(|r| r.steps.to_le_bytes()).collect();
        let hashes: Vec<u8> = out.iter().flat_map(|r| r.hash.to_le_bytes()).collect();
        let keys: Vec<u8> = self.slots.iter().flat_map(|s| s.ep.seed.to_le_bytes()).collect();
        Ok([
            f32_bytes(py, &obs),
            f32_bytes(py, &rewards),
            PyBytes::new(py, &codes),
            f32_bytes(py, &fin),
            PyBytes::new(py, &steps),
            PyBytes::new(py, &hashes),
            PyBytes::new(py, &keys),
        ])
    }
}

/// A stage checkpoint: the ten heads, the count table, and the UBRL rule over them.
#[pyclass(module = "ubrl._ubrl", frozen)]
struct Stage {
    st: algo::stage::Stage,
}

#[pymethods]
impl Stage {
    /// Load and check every file of the stage folder `path` (refused as the Rust tools refuse it).
    #[new]
    fn new(path: &str) -> PyResult<Stage> {
        let st = algo::stage::Stage::load(Path::new(path)).map_err(PyValueError::new_err)?;
        Ok(Stage { st })
    }

    #[getter]
    fn heads(&self) -> usize {
        self.st.net.cfg.heads
    }

    #[getter]
    fn n_actions(&self) -> usize {
        self.st.net.cfg.n_actions
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.st.net.cfg.obs_dim
    }

    #[getter]
    fn frames(&self) -> u64 {
        self.st.meta.frames
    }

    #[getter]
    fn updates(&self) -> u64 {
        self.st.meta.updates
    }

    /// The scenario the stage was trained in, as JSON.
    fn scenario_json(&self) -> String {
        serde_json::to_string(&self.st.meta.scenario).expect("configs serialise")
    }

    /// Q-values of every head for n row-major observations (f32 bytes): f32 bytes `[n][E][A]`.
    fn q<'py>(&self, py: Python<'py>, obs: &[u8]) -> PyResult<Bound<'py, PyBytes>> {
        let x = f32s(obs)?;
        let rows = py
            .detach(|| self.st.net.q_rows(&x))
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        let flat: Vec<f32> = rows.iter().flatten().flatten().copied().collect();
        Ok(f32_bytes(py, &flat))
    }

    /// N_t(s, a) at one observation (f32 bytes).
    fn n_t(&self, obs: &[u8], action: usize) -> PyResult<u32> {
        let s = self.one_row(obs)?;
        self.check_action(action)?;
        Ok(self.st.counts.count(&s, action))
    }

    /// UBRL's decision at one observation: (action, whether the RL action was used, why not).
    /// Absent thresholds are `UbrlParams`' defaults.
    #[pyo3(signature = (obs, baseline_action, p_thres=None, n_thres=None))]
    fn ubrl_action(
        &self,
        obs: &[u8],
        baseline_action: usize,
        p_thres: Option<f32>,
        n_thres: Option<u32>,
    ) -> PyResult<(usize, bool, Option<String>)> {
        let d = algo::ubrl::UbrlParams::default();
        let p = algo::ubrl::UbrlParams {
            p_thres: p_thres.unwrap_or(d.p_thres),
            n_thres: n_thres.unwrap_or(d.n_thres),
            ..d
        };
        p.validate().map_err(|e| PyValueError::new_err(e.to_string()))?;
        self.check_action(baseline_action)?;
        let s = self.one_row(obs)?;
        let q = self.st.net.q(&s).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let d = algo::ubrl::decide(&q, baseline_action, |a| self.st.counts.count(&s, a), &p);
        Ok((d.action, d.used_rl(), d.fallback.map(|f| format!("{f:?}"))))
    }
}

impl Stage {
    fn one_row(&self, obs: &[u8]) -> PyResult<Vec<f32>> {
        let s = f32s(obs)?;
        if s.len() != self.st.net.cfg.obs_dim {
            return Err(PyValueError::new_err(format!(
                "an observation of {} numbers; this stage takes {}",
                s.len(),
                self.st.net.cfg.obs_dim
            )));
        }
        Ok(s)
    }

    fn check_action(&self, a: usize) -> PyResult<()> {
        let n = self.st.net.cfg.n_actions;
        if a >= n {
            return Err(PyIndexError::new_err(format!(
                "action {a} is not one of the {n} actions"
            )));
        }
        Ok(())
    }
}

/// `sim::digest` of state hashes in order: equal to the `hash_digest` `eval` writes for the same
/// episodes.
#[pyfunction]
fn digest(hashes: Vec<u64>) -> String {
    format!("{:016x}", sim::digest(hashes))
}

/// The one-letter outcome code `eval` uses in its `outcomes` strings.
#[pyfunction]
fn outcome_letter(outcome: &str) -> PyResult<char> {
    let o = [
        sim::Outcome::Success,
        sim::Outcome::Collision,
        sim::Outcome::Stuck,
        sim::Outcome::Timeout,
    ]
    .into_iter()
    .find(|&o| outcome_name(o) == outcome)
    .ok_or_else(|| PyValueError::new_err(format!("unknown outcome {outcome:?}")))?;
    Ok(eval::outcome_letter(o))
}

#[pymodule]
fn _ubrl(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Scenario>()?;
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Stage>()?;
    m.add_function(wrap_pyfunction!(digest, m)?)?;
    m.add_function(wrap_pyfunction!(outcome_letter, m)?)?;
    Ok(())
}
