//! The UBRL decision rule (paper Alg. 2, Eqs. confidence/switch1/visit_times_thres/max_confidence)
//! and the lattice-guarded exploration rule (Alg. 1). Pure functions of a Q table (heads × actions),
//! the baseline action and the training counts.

use crate::qtable::argmax;
pub use crate::qtable::{mean_var, QTable};
use rand::Rng;
use serde::Serialize;

/// Thresholds of the bound.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UbrlParams {
    /// P_o must exceed this (the share of heads that prefer a_rl to a_rb). 1 ⇒ never RL.
    pub p_thres: f32,
    /// The deployment bound (the paper's n_thres): both N_t(s, a_rl) and N_t(s, a_rb) must reach
    /// this for UBRL to take the RL action.
    pub n_thres: u32,
    /// Deployment guard (not in the paper; off by default): the RL action must also pass the
    /// planner's own collision check against constant-velocity predictions over the horizon, as
    /// the baseline's action does. Counts gathered under one world's dynamics vouch for cells in
    /// another; the planner's check does not depend on what was trained (`docs/experiments.md`,
    /// session 12).
    pub planner_guard: bool,
    /// Ceiling on the variance across heads of Q(s, a_rl) (the authors' code also thresholds it at
    /// 0.05); `None` (the default) is the paper's Alg. 2, which has no variance test at deployment.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub var_thres: Option<f32>,
}

impl Default for UbrlParams {
    fn default() -> Self {
        // The authors' code: "better" in more than 5 of 10 heads, and 40 training uses at test time.
        UbrlParams {
            p_thres: 0.5,
            n_thres: 40,
            planner_guard: false,
            var_thres: None,
        }
    }
}

/// A `UbrlParams` outside its ranges.
#[derive(Debug, PartialEq, thiserror::Error)]
#[error("invalid UBRL thresholds: {0}")]
pub struct UbrlParamsError(pub String);

impl UbrlParams {
    /// The one range check of the thresholds (every front end calls it).
    pub fn validate(&self) -> Result<(), UbrlParamsError> {
        if !(self.p_thres.is_finite() && (0.0..=1.0).contains(&self.p_thres)) {
            return Err(UbrlParamsError(format!(
                "p_thres must lie in [0, 1], got {}",
                self.p_thres
            )));
        }
        if let Some(v) = self.var_thres {
            if !(v.is_finite() && v >= 0.0) {
                return Err(UbrlParamsError(format!("var_thres must be finite and >= 0, got {v}")));
            }
        }
        Ok(())
    }

    /// The paper's rule with the planner guard on.
    pub fn guarded(self) -> UbrlParams {
        UbrlParams {
            planner_guard: true,
            ..self
        }
    }
}

/// Why the baseline action was used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// No action is preferred to a_rb by any head (a_rl = a_rb).
    NoBetterAction,
    /// Mean Q of a_rl below that of a_rb.
    MeanQ,
    /// P_o <= p_thres.
    Vote,
    /// N_t(s, a_rl) < n_thres.
    CountRl,
    /// N_t(s, a_rb) < n_thres.
    CountRb,
    /// Var Q(s, a_rl) above `var_thres`.
    Variance,
    /// The planner's collision check refuses a_rl (`planner_guard`).
    Guard,
}

/// Which branch acted, and every number that decided it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Decision {
    pub action: usize,
    pub a_rl: usize,
    pub a_rb: usize,
    /// `None` when the RL action was used.
    pub fallback: Option<Fallback>,
    pub p_o: f32,
    pub mean_q_rl: f32,
    pub mean_q_rb: f32,
    /// Variance across heads of Q(s, a_rl) and Q(s, a_rb).
    pub var_q_rl: f32,
    pub var_q_rb: f32,
    pub n_rl: u32,
    pub n_rb: u32,
}

impl Decision {
    pub fn used_rl(&self) -> bool {
        self.fallback.is_none()
    }
}

/// a_rl by vote: the action the most heads rate strictly above a_rb. Ties go to the higher mean Q,
/// then to the lower index; a_rb itself gets no votes, so with no vote at all a_rl = a_rb.
pub fn vote(q: QTable, a_rb: usize) -> (usize, u32) {
    let n_actions = q[0].len();
    let mut best = (a_rb, 0u32, f32::NEG_INFINITY);
    for a in 0..n_actions {
        if a == a_rb {
            continue;
        }
        let votes = q.iter().filter(|h| h[a] > h[a_rb]).count() as u32;
        if votes == 0 {
            continue;
        }
        let mean = mean_var(q, a).0;
        if votes > best.1 || (votes == best.1 && mean > best.2) {
            best = (a, votes, mean);
        }
    }
    (best.0, best.1)
}

/// The UBRL action at one state without the planner's verdicts (`planner_guard` then never
/// refuses). `count(a)` is N_t(s, a).
pub fn decide(q: QTable, a_rb: usize, count: impl Fn(usize) -> u32, p: &UbrlParams) -> Decision {
    decide_guarded(q, a_rb, count, |_| false, p)
}

/// The UBRL action at one state. `count(a)` is N_t(s, a); `collides(a)` is the planner's verdict on
/// action `a` (read only when `planner_guard` is on). The tests run in the paper's order, then the
/// two optional ones, so with both off the rule is exactly Alg. 2.
pub fn decide_guarded(
    q: QTable,
    a_rb: usize,
    count: impl Fn(usize) -> u32,
    collides: impl Fn(usize) -> bool,
    p: &UbrlParams,
) -> Decision {
    let (a_rl, votes) = vote(q, a_rb);
    let (mean_q_rl, var_q_rl) = mean_var(q, a_rl);
    let (mean_q_rb, var_q_rb) = mean_var(q, a_rb);
    let p_o = votes as f32 / q.len() as f32;
    let (n_rl, n_rb) = (count(a_rl), count(a_rb));
    let fallback = if a_rl == a_rb {
        Some(Fallback::NoBetterAction)
    } else if mean_q_rl < mean_q_rb {
        Some(Fallback::MeanQ)
    } else if p_o <= p.p_thres {
        Some(Fallback::Vote)
    } else if n_rl < p.n_thres {
        Some(Fallback::CountRl)
    } else if n_rb < p.n_thres {
        Some(Fallback::CountRb)
    } else if p.var_thres.is_some_and(|v| var_q_rl > v) {
        Some(Fallback::Variance)
    } else if p.planner_guard && collides(a_rl) {
        Some(Fallback::Guard)
    } else {
        None
    };
    Decision {
        action: if fallback.is_none() { a_rl } else { a_rb },
        a_rl,
        a_rb,
        fallback,
        p_o,
        mean_q_rl,
        mean_q_rb,
        var_q_rl,
        var_q_rb,
        n_rl,
        n_rb,
    }
}

/// The paper's DRL comparison policy: argmax of the heads' mean Q (ties to the lower index).
pub fn drl_action(q: QTable) -> usize {
    // `argmax`'s rule over the means, without collecting them (this runs at every DRL decision).
    (1..q[0].len())
        .fold((0, mean_var(q, 0).0), |(b, mb), a| {
            let m = mean_var(q, a).0;
            if m > mb {
                (a, m)
            } else {
                (b, mb)
            }
        })
        .0
}

/// Exploration settings (paper Alg. 1 and Table I).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExploreParams {
    /// Variance threshold on Q(s, a_rb) across heads (the authors threshold the variance: 0.05).
    pub sigma_thres: f32,
    /// The gate's count: N_t(s, a_rb) must exceed this before exploration leaves the baseline
    /// (the authors used 30 while training). Named `n_thres` in older configs.
    #[serde(alias = "n_thres")]
    pub gate_n_thres: u32,
    /// ε-greedy schedule: ε = max(eps_end, eps_start · (1 − frames / eps_frames)).
    pub eps_start: f32,
    pub eps_end: f32,
    pub eps_frames: u64,
    /// Where the ε-random action applies.
    pub eps_mode: EpsMode,
    /// A random action is held for a duration drawn uniformly from 1..=hold decisions (temporally
    /// extended ε-greedy, Dabney et al. 2021); holds start at rate ε / mean duration, so about a
    /// share ε of decisions stays random. 1 = the classic one-decision ε-greedy. At 10 Hz one random
    /// decision followed by the baseline moves the car a few centimetres, so the data never shows
    /// what keeping on going would have cost or won.
    pub hold: u32,
}

/// A random action being held (see [`ExploreParams::hold`]): the action and the decisions left.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Held {
    pub action: u8,
    pub left: u32,
}

/// Where exploration's random actions happen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpsMode {
    /// Only once the gate is open, as ε-greedy on head k (the paper's text).
    Gated,
    /// At every decision, before the gate (the authors' code): the baseline's own states get tried
    /// with every action, so the ensemble sees what leaving the baseline costs where the baseline
    /// would never leave it.
    Always,
}

impl Default for ExploreParams {
    fn default() -> Self {
        ExploreParams {
            sigma_thres: 0.05,
            gate_n_thres: 30,
            eps_start: 0.2,
            eps_end: 0.01,
            eps_frames: 300_000,
            eps_mode: EpsMode::Gated,
            hold: 1,
        }
    }
}

impl ExploreParams {
    pub fn epsilon(&self, frames: u64) -> f32 {
        (self.eps_start * (1.0 - frames as f32 / self.eps_frames.max(1) as f32)).max(self.eps_end)
    }
}

/// What the exploring actor did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ExploreBranch {
    /// The gate was closed: the baseline action.
    Baseline,
    /// Head k's greedy action.
    Greedy,
    /// A uniformly random action.
    Random,
}

/// Lattice-guarded exploration: the baseline action until the ensemble agrees on Q(s, a_rb)
/// (variance below `sigma_thres`) and the pair has been trained more than `gate_n_thres` times; then
/// ε-greedy on the episode's head `k`. `held` carries a random action still being held across
/// decisions (`None` at an episode's start); a hold runs its course whatever the gate says.
#[allow(clippy::too_many_arguments)]
pub fn explore(
    q: QTable,
    k: usize,
    a_rb: usize,
    n_rb: u32,
    frames: u64,
    p: &ExploreParams,
    held: &mut Option<Held>,
    rng: &mut impl Rng,
) -> (usize, ExploreBranch) {
    // A hold with nothing left (only a hand-edited resume file has one) is simply over.
    if let Some(h) = held.take().filter(|h| h.left > 0) {
        if h.left > 1 {
            *held = Some(Held { left: h.left - 1, ..h });
        }
        return ((h.action as usize).min(q[0].len() - 1), ExploreBranch::Random);
    }
    let (_, var) = mean_var(q, a_rb);
    let open = var < p.sigma_thres && n_rb > p.gate_n_thres;
    let hold = p.hold.max(1);
    let start = p.epsilon(frames) * 2.0 / (hold + 1) as f32;
    if (open || p.eps_mode == EpsMode::Always) && rng.gen::<f32>() < start {
        let a = rng.gen_range(0..q[0].len());
        if hold > 1 {
            let d = rng.gen_range(1..=hold);
            if d > 1 {
                *held = Some(Held {
                    action: a as u8,
                    left: d - 1,
                });
            }
        }
        return (a, ExploreBranch::Random);
    }
    if !open {
        return (a_rb, ExploreBranch::Baseline);
    }
    (argmax(&q[k]), ExploreBranch::Greedy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn table(rows: &[&[f32]]) -> Vec<Vec<f32>> {
        rows.iter().map(|r| r.to_vec()).collect()
    }

    /// 10 heads, 4 actions; every head rates action 2 best and a_rb = 0 worst.
    fn unanimous() -> Vec<Vec<f32>> {
        (0..10).map(|h| vec![0.1, 0.3, 0.9 + h as f32 * 0.001, 0.2]).collect()
    }

    #[test]
    fn p_thres_one_is_always_the_baseline() {
        let q = unanimous();
        let d = decide(
            &q,
            0,
            |_| 1000,
            &UbrlParams {
                p_thres: 1.0,
                n_thres: 0,
                ..Default::default()
            },
        );
        assert_eq!(d.action, 0);
        assert_eq!(d.fallback, Some(Fallback::Vote));
        assert_eq!(d.p_o, 1.0);
    }

    #[test]
    fn counts_below_n_thres_give_the_baseline() {
        let q = unanimous();
        let d = decide(
            &q,
            0,
            |a| if a == 2 { 5 } else { 1000 },
            &UbrlParams {
                p_thres: 0.5,
                n_thres: 40,
                ..Default::default()
            },
        );
        assert_eq!((d.action, d.fallback), (0, Some(Fallback::CountRl)));
        let d = decide(
            &q,
            0,
            |a| if a == 0 { 39 } else { 1000 },
            &UbrlParams {
                p_thres: 0.5,
                n_thres: 40,
                ..Default::default()
            },
        );
        assert_eq!((d.action, d.fallback), (0, Some(Fallback::CountRb)));
    }

    #[test]
    fn planner_guard_refuses_an_action_the_planner_predicts_to_collide() {
        let q = unanimous();
        let on = UbrlParams::default().guarded();
        let d = decide_guarded(&q, 0, |_| 100, |a| a == 2, &on);
        assert_eq!((d.a_rl, d.action, d.fallback), (2, 0, Some(Fallback::Guard)));
        // A clear action passes, and with the guard off the verdict is never read.
        let d = decide_guarded(&q, 0, |_| 100, |a| a == 3, &on);
        assert_eq!((d.action, d.fallback), (2, None));
        let d = decide_guarded(&q, 0, |_| 100, |_| panic!("read"), &UbrlParams::default());
        assert_eq!((d.action, d.fallback), (2, None));
        // p_thres = 1 stays the baseline whatever the guard says.
        let one = UbrlParams { p_thres: 1.0, ..on };
        assert_eq!(decide_guarded(&q, 0, |_| 100, |_| false, &one).action, 0);
    }

    #[test]
    fn var_thres_refuses_an_uncertain_action() {
        // Heads agree a_rl = 1 beats a_rb but spread widely on it: variance 0.04.
        let q: Vec<Vec<f32>> = (0..10).map(|h| vec![0.0, if h % 2 == 0 { 0.3 } else { 0.7 }]).collect();
        let (_, var) = mean_var(&q, 1);
        assert!((var - 0.04).abs() < 1e-6);
        let p = |v| UbrlParams {
            var_thres: Some(v),
            n_thres: 0,
            ..Default::default()
        };
        assert_eq!(decide(&q, 0, |_| 1, &p(0.05)).fallback, None);
        assert_eq!(decide(&q, 0, |_| 1, &p(0.03)).fallback, Some(Fallback::Variance));
    }

    #[test]
    fn params_validate_names_the_bad_number() {
        assert!(UbrlParams::default().validate().is_ok());
        let e = UbrlParams {
            p_thres: 1.5,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("p_thres must lie in [0, 1]"), "{e}");
        let e = UbrlParams {
            p_thres: f32::NAN,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("p_thres"), "{e}");
        let e = UbrlParams {
            var_thres: Some(-1.0),
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("var_thres"), "{e}");
    }

    #[test]
    fn unanimous_well_counted_better_action_is_taken() {
        let q = unanimous();
        let d = decide(&q, 0, |_| 40, &UbrlParams::default());
        assert_eq!(d.action, 2);
        assert!(d.used_rl());
        assert_eq!(d.a_rl, 2);
        assert!(d.mean_q_rl > d.mean_q_rb);
    }

    #[test]
    fn mean_q_and_vote_conditions() {
        // 6 of 10 heads slightly prefer action 1, 4 heads strongly prefer a_rb: the vote says 1 but
        // the mean says a_rb.
        let mut q = vec![vec![0.5f32, 0.51]; 6];
        q.extend(vec![vec![0.9f32, 0.1]; 4]);
        let d = decide(
            &q,
            0,
            |_| 100,
            &UbrlParams {
                p_thres: 0.5,
                n_thres: 0,
                ..Default::default()
            },
        );
        assert_eq!((d.a_rl, d.action, d.fallback), (1, 0, Some(Fallback::MeanQ)));
        // 5 of 10 heads: P_o = 0.5 is not > 0.5.
        let mut q = vec![vec![0.5f32, 0.9]; 5];
        q.extend(vec![vec![0.5f32, 0.4]; 5]);
        let d = decide(&q, 0, |_| 100, &UbrlParams::default());
        assert_eq!(d.fallback, Some(Fallback::Vote));
        // Nobody prefers anything to a_rb.
        let q = table(&[&[0.9, 0.1], &[0.9, 0.1]]);
        assert_eq!(
            decide(&q, 0, |_| 100, &UbrlParams::default()).fallback,
            Some(Fallback::NoBetterAction)
        );
    }

    #[test]
    fn ties_go_to_higher_mean_then_lower_index() {
        // Actions 1 and 2 both beat a_rb in every head; 2 has the higher mean.
        let q = vec![vec![0.0f32, 0.5, 0.6]; 10];
        assert_eq!(vote(&q, 0), (2, 10));
        // Equal means: the lower index.
        let q = vec![vec![0.0f32, 0.5, 0.5]; 10];
        assert_eq!(vote(&q, 0), (1, 10));
        // Ties in Q against a_rb are not votes (strictly better only).
        let q = vec![vec![0.5f32, 0.5]; 10];
        assert_eq!(vote(&q, 0), (0, 0));
    }

    #[test]
    fn exploration_gate() {
        let p = ExploreParams::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        // Heads disagree about a_rb: baseline.
        let q: Vec<Vec<f32>> = (0..10).map(|h| vec![h as f32 / 10.0, 1.0]).collect();
        assert_eq!(
            explore(&q, 3, 0, 1000, 0, &p, &mut None, &mut rng).1,
            ExploreBranch::Baseline
        );
        // They agree but the pair is rarely trained: baseline.
        let q = vec![vec![0.5f32, 0.9]; 10];
        assert_eq!(
            explore(&q, 3, 0, 30, 0, &p, &mut None, &mut rng).1,
            ExploreBranch::Baseline
        );
        // Open gate: mostly head k's greedy action, sometimes random (eps 0.2 at frame 0).
        let picks: Vec<_> = (0..1000)
            .map(|_| explore(&q, 3, 0, 31, 0, &p, &mut None, &mut rng))
            .collect();
        let random = picks.iter().filter(|p| p.1 == ExploreBranch::Random).count();
        assert!((150..250).contains(&random), "{random}");
        assert!(picks.iter().filter(|p| p.1 == ExploreBranch::Greedy).all(|p| p.0 == 1));
        assert!((p.epsilon(300_000) - 0.01).abs() < 1e-6);
        // The authors' placement: random actions at rate ε even where the gate is closed; the other
        // decisions stay the baseline's.
        let always = ExploreParams {
            eps_mode: EpsMode::Always,
            ..p
        };
        let closed = vec![vec![0.5f32, 0.9]; 10];
        let picks: Vec<_> = (0..1000)
            .map(|_| explore(&closed, 3, 0, 0, 0, &always, &mut None, &mut rng))
            .collect();
        let random = picks.iter().filter(|p| p.1 == ExploreBranch::Random).count();
        assert!((150..250).contains(&random), "{random}");
        assert!(picks
            .iter()
            .all(|p| p.1 == ExploreBranch::Random || p == &(0, ExploreBranch::Baseline)));
    }

    #[test]
    fn held_random_actions_run_their_course() {
        let p = ExploreParams {
            eps_mode: EpsMode::Always,
            hold: 9,
            ..ExploreParams::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // The gate stays closed (heads disagree), so every non-random decision is the baseline's.
        let q: Vec<Vec<f32>> = (0..10).map(|h| vec![h as f32 / 10.0, 1.0, 0.3, 0.2]).collect();
        let mut held = None;
        let picks: Vec<_> = (0..20_000)
            .map(|_| explore(&q, 3, 0, 0, 0, &p, &mut held, &mut rng))
            .collect();
        // Runs of one random action: mean length (1 + 9) / 2 = 5, never longer than 9.
        let mut runs = Vec::new();
        let mut i = 0;
        while i < picks.len() {
            if picks[i].1 == ExploreBranch::Random {
                let j = (i..picks.len()).find(|&j| picks[j] != picks[i]).unwrap_or(picks.len());
                runs.push(j - i);
                i = j;
            } else {
                i += 1;
            }
        }
        // Back-to-back holds of the same action merge, so runs can exceed 9 only rarely.
        assert!(runs.iter().filter(|&&r| r > 9).count() * 50 < runs.len(), "{runs:?}");
        let mean = runs.iter().sum::<usize>() as f64 / runs.len() as f64;
        assert!((4.0..6.5).contains(&mean), "mean hold {mean}");
        // About a share ε = 0.2 of decisions random.
        let share = picks.iter().filter(|p| p.1 == ExploreBranch::Random).count() as f64 / picks.len() as f64;
        assert!((0.15..0.25).contains(&share), "random share {share}");
        // A hold continues once started, whatever the gate: a wide-open gate with ε = 0 still plays it.
        let mut held = Some(Held { action: 2, left: 2 });
        let no_eps = ExploreParams {
            eps_start: 0.0,
            eps_end: 0.0,
            ..p
        };
        let open = vec![vec![0.5f32, 0.9, 0.1, 0.1]; 10];
        let seq: Vec<_> = (0..3)
            .map(|_| explore(&open, 3, 0, 1000, 0, &no_eps, &mut held, &mut rng))
            .collect();
        assert_eq!(
            seq,
            vec![
                (2, ExploreBranch::Random),
                (2, ExploreBranch::Random),
                (1, ExploreBranch::Greedy)
            ]
        );
        // A hold with nothing left is over, not a wrap-around to four billion decisions.
        let mut held = Some(Held { action: 2, left: 0 });
        assert_eq!(
            explore(&open, 3, 0, 1000, 0, &no_eps, &mut held, &mut rng),
            (1, ExploreBranch::Greedy)
        );
        assert_eq!(held, None);
    }

    #[test]
    fn drl_is_argmax_of_mean() {
        let q = table(&[&[0.1, 0.9, 0.5], &[0.3, 0.2, 0.6]]);
        assert_eq!(drl_action(&q), 1);
    }
}
