//! The native backend: each head's forward and backward passes written out over GEMMs
//! (`kernels`) on the rows its results are read at, heads in parallel on rayon, and Adam as one
//! fused loop over each head's weights, run either as a pass of its own or, when the ensemble left
//! it pending, in the next update's task for that head. The default, and on a CPU the fastest
//! (README, "Learner backends").

use super::backend::{Backend, Learned};
use super::kernels::{add_prior, head_backward, head_forward, infer_rows, sum_sq};
use super::{dims, dims_h, Adam, HeadParams, NetConfig, NetError, Parts, Pass, LAYERS, MOMENT_FLOOR};
use crate::td::{self, TrainBatch};
use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// The ten heads, each owning its weights, moments and scratch.
#[derive(Clone, Debug)]
pub(super) struct Native {
    pub(super) cfg: NetConfig,
    pub(super) heads: Vec<Head>,
}

impl Backend for Native {
    fn q_heads(&self, obs: &[f32], n: usize) -> Result<Vec<Vec<f32>>, NetError> {
        let d = dims(&self.cfg);
        Ok(self
            .heads
            .iter()
            .map(|h| {
                let mut q = infer_rows(&h.online, &d, &self.cfg.input_affine, obs, n);
                add_prior(&mut q, h.prior.as_ref(), &self.cfg, obs, n);
                q
            })
            .collect())
    }

    fn learn(&mut self, first: Option<&Adam>, pass: &Pass, batch: &TrainBatch) -> Result<Learned, NetError> {
        use rayon::prelude::*;
        // Only the next states the target reads are run (`td::next_rows`), and each head runs only
        // the transitions it reads (`td::head_reads`: those its bootstrap mask keeps).
        let rows = td::next_rows(pass.mode, batch);
        let heads = self.heads.len();
        let per_head: Vec<HeadStep> = self
            .heads
            .par_iter_mut()
            .enumerate()
            .map(|(e, h)| {
                // The previous update's Adam step, in the task that reads the weights next: no
                // pass of its own to wait for, and the weights it writes are still in this core's
                // cache for the forward pass.
                if let Some(adam) = first {
                    h.adam(adam);
                }
                let inputs = Inputs::of_head(batch, &rows, td::head_rows(&batch.masks, e, heads), pass.cfg.obs_dim);
                h.learn(e, pass, &inputs, batch)
            })
            .collect();
        let sq = per_head.iter().map(|p| p.sq).sum();
        let mut out = Learned {
            sq,
            next_rows: (rows.target.len(), rows.online.len()),
            ..Default::default()
        };
        for p in per_head {
            out.loss.push(p.loss);
            out.tds.push(p.tds);
            out.q_taken.push(p.q_taken);
        }
        Ok(out)
    }

    fn apply(&mut self, adam: &Adam) -> Result<(), NetError> {
        use rayon::prelude::*;
        self.heads.par_iter_mut().for_each(|h| h.adam(adam));
        Ok(())
    }

    fn copy_target(&mut self) -> Result<(), NetError> {
        for h in &mut self.heads {
            h.target = h.online.clone();
        }
        Ok(())
    }

    fn tensors(&self, parts: Parts) -> Result<HashMap<String, Tensor>, NetError> {
        self.image(parts)
    }

    fn gradients(&self) -> Result<HashMap<String, Tensor>, NetError> {
        self.grad_image()
    }
}

/// Everything one head owns: online and target weights, Adam moments, scratch.
#[derive(Clone, Debug)]
pub(super) struct Head {
    /// The fixed prior network, if `prior_scale > 0`.
    pub(super) prior: Option<HeadParams>,
    pub(super) online: HeadParams,
    pub(super) target: HeadParams,
    pub(super) m: HeadParams,
    pub(super) v: HeadParams,
    pub(super) grads: HeadParams,
    acts: [Vec<f32>; LAYERS],
    /// The target and prior passes' layer buffers, kept from step to step.
    scratch: [Vec<f32>; LAYERS],
}

/// What one head's pass of a step yields.
struct HeadStep {
    tds: Vec<f32>,
    loss: f32,
    /// Σ gradient² (for the global norm).
    sq: f64,
    /// Q(s, a) of the batch's states and actions (the diagnostics' mean Q and head variance).
    q_taken: Vec<f32>,
}

impl Head {
    /// A head with these online weights (the target a copy), zero moments and no prior.
    pub(super) fn new(online: HeadParams, prior: Option<HeadParams>) -> Head {
        let zeros = HeadParams {
            w: online.w.iter().map(|w| vec![0.0; w.len()]).collect(),
            b: online.b.iter().map(|b| vec![0.0; b.len()]).collect(),
        };
        Head {
            prior,
            target: online.clone(),
            m: zeros.clone(),
            v: zeros.clone(),
            grads: zeros,
            acts: Default::default(),
            scratch: Default::default(),
            online,
        }
    }

    /// Forward, TD errors and backward for head `e` on the rows `inputs` gathered. TD errors and
    /// Q-values of the rows it does not run are NaN (nothing reads them, `td::head_reads`).
    fn learn(&mut self, e: usize, pass: &Pass, inputs: &Inputs, batch: &TrainBatch) -> HeadStep {
        let (cfg, bsz) = (&pass.cfg, batch.len());
        let (d, a_n, affine) = (dims(cfg), cfg.n_actions, &cfg.input_affine);
        let (own, n_own) = (&inputs.own, inputs.own.len());
        // The head's states come first in the online input, so the stored layer inputs the
        // backward pass reads are their rows.
        let n_on = n_own + inputs.online_rows.len();
        let mut q_rows = head_forward(&self.online, &d, affine, &inputs.online, n_on, &mut self.acts);
        let qo_rows = q_rows.split_off(n_own * a_n);
        let mut q = scatter(&q_rows, own, a_n, bsz);
        let mut qo = pass
            .mode
            .uses_online_next()
            .then(|| scatter(&qo_rows, &inputs.online_rows, a_n, bsz));
        let mut scratch = std::mem::take(&mut self.scratch);
        let n_t = inputs.target_rows.len();
        let qt_rows = head_forward(&self.target, &d, affine, &inputs.target, n_t, &mut scratch);
        let mut qt = scatter(&qt_rows, &inputs.target_rows, a_n, bsz);
        self.add_prior_rows(cfg, inputs, bsz, [&mut q, &mut qt], qo.as_mut(), &mut scratch);
        self.scratch = scratch;
        let hq = td::HeadQ {
            q: &q,
            target_next: &qt,
            online_next: qo.as_deref(),
        };
        let td::HeadLoss { mut tds, loss, grad: g } =
            td::head_loss(e, a_n, pass.mode, pass.bounds, &pass.discounts, batch, &hq);
        let acts = std::mem::take(&mut self.acts);
        // The rows the mask keeps, as positions among the head's own rows (all of them unless
        // some transition is kept by no head).
        let keep: Vec<usize> = (0..n_own).filter(|&j| batch.masks[own[j]] >> e & 1 == 1).collect();
        backward_kept(
            &self.online,
            &d,
            &acts,
            gather(&g, own, a_n),
            &keep,
            n_own,
            &mut self.grads,
        );
        self.acts = acts;
        let sq: f64 = self.grads.w.iter().chain(&self.grads.b).map(|g| sum_sq(g)).sum();
        let mut q_taken = vec![f32::NAN; bsz];
        let mut read = vec![false; bsz];
        for &i in own {
            q_taken[i] = q[i * a_n + batch.actions[i] as usize];
            read[i] = true;
        }
        tds.iter_mut()
            .zip(&read)
            .filter(|(_, &r)| !r)
            .for_each(|(t, _)| *t = f32::NAN);
        HeadStep { tds, loss, sq, q_taken }
    }

    /// The prior's values added to the online Q at the head's states and to the target's (and the
    /// online network's) at its next states: the prior is part of every Q the head reports; the
    /// gradient flows only into the trained network.
    fn add_prior_rows(
        &self,
        cfg: &NetConfig,
        inputs: &Inputs,
        bsz: usize,
        [q, qt]: [&mut Vec<f32>; 2],
        qo: Option<&mut Vec<f32>>,
        scratch: &mut [Vec<f32>; LAYERS],
    ) {
        let Some(p) = self.prior.as_ref() else { return };
        let (pd, a_n, affine) = (dims_h(cfg, cfg.prior_hidden), cfg.n_actions, &cfg.input_affine);
        let n_own = inputs.own.len();
        let ps = head_forward(p, &pd, affine, &inputs.online, n_own, scratch);
        let ps = scatter(&ps, &inputs.own, a_n, bsz);
        let pn = head_forward(p, &pd, affine, &inputs.target, inputs.target_rows.len(), scratch);
        let pn = scatter(&pn, &inputs.target_rows, a_n, bsz);
        let k = cfg.prior_scale;
        q.iter_mut().zip(&ps).for_each(|(v, p)| *v += k * p);
        qt.iter_mut().zip(&pn).for_each(|(v, p)| *v += k * p);
        if let Some(qo) = qo {
            qo.iter_mut().zip(&pn).for_each(|(v, p)| *v += k * p);
        }
    }

    /// Adam on the online weights with the clipped gradient and, in the same pass over each
    /// tensor, target ← target + τ·(online − target) (one pass over the weights, not two).
    fn adam(&mut self, a: &Adam) {
        let Head {
            online,
            target,
            m,
            v,
            grads,
            ..
        } = self;
        let tensors = online
            .w
            .iter_mut()
            .chain(online.b.iter_mut())
            .zip(target.w.iter_mut().chain(target.b.iter_mut()))
            .zip(m.w.iter_mut().chain(m.b.iter_mut()))
            .zip(v.w.iter_mut().chain(v.b.iter_mut()))
            .zip(grads.w.iter().chain(grads.b.iter()));
        for ((((p, t), m), v), g) in tensors {
            if a.tau > 0.0 {
                adam_tensor::<true>(a, p, t, m, v, g);
            } else {
                adam_tensor::<false>(a, p, t, m, v, g);
            }
        }
    }
}

/// One tensor's Adam step, and with `POLYAK` its target's step towards the new weights.
#[inline(always)]
fn adam_tensor<const POLYAK: bool>(a: &Adam, p: &mut [f32], t: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
    for ((((p, t), m), v), g) in p
        .iter_mut()
        .zip(t.iter_mut())
        .zip(m.iter_mut())
        .zip(v.iter_mut())
        .zip(g)
    {
        let g = g * a.scale;
        // Where a gradient is exactly zero (a dead unit) the moments decay geometrically through
        // the subnormal floats, which x86 computes in microcode: in real training that made this
        // loop three times slower than on random data. Below MOMENT_FLOOR a moment moves no weight
        // (lr·m/(√v + ε) < 1e-25), so it is set to zero instead.
        let mn = a.b1 * *m + (1.0 - a.b1) * g;
        let vn = a.b2 * *v + (1.0 - a.b2) * g * g;
        *m = if mn.abs() < MOMENT_FLOOR { 0.0 } else { mn };
        *v = if vn < MOMENT_FLOOR { 0.0 } else { vn };
        *p -= a.lr_t * *m / (v.sqrt() + a.eps);
        if POLYAK {
            *t += a.tau * (*p - *t);
        }
    }
}

/// The backward pass over the rows `keep` of the `n` the forward pass ran (`acts` and the gradient
/// rows `g`): those head `e`'s bootstrap mask keeps. A transition outside the mask has an all-zero
/// gradient row, so leaving it out of the backward GEMMs drops exact zeros and changes no bit of
/// the result (`dropping_masked_rows_changes_no_bit`). Each head runs only the transitions it reads
/// (`td::head_reads`), so `keep` is every row unless some transition is kept by no head.
fn backward_kept(
    p: &HeadParams,
    d: &[(usize, usize); LAYERS],
    acts: &[Vec<f32>; LAYERS],
    g: Vec<f32>,
    keep: &[usize],
    n: usize,
    grads: &mut HeadParams,
) {
    if keep.len() == n {
        return head_backward(p, d, acts, g, n, grads);
    }
    if keep.is_empty() {
        grads.w.iter_mut().chain(grads.b.iter_mut()).for_each(|v| v.fill(0.0));
        return;
    }
    let a_n = d[LAYERS - 1].1;
    let kept: [Vec<f32>; LAYERS] = std::array::from_fn(|l| gather(&acts[l], keep, d[l].0));
    head_backward(p, d, &kept, gather(&g, keep, a_n), keep.len(), grads);
}

/// What one head's pass of a step reads: the online network's input (the states of the head's own
/// rows, then the next states of `online_rows`) and the target network's (the next states of
/// `target_rows`). Every row list is in batch order.
struct Inputs {
    /// The transitions the head reads (`td::head_rows`).
    own: Vec<usize>,
    online: Vec<f32>,
    target: Vec<f32>,
    /// `td::next_rows`' online rows among `own`.
    online_rows: Vec<usize>,
    /// `td::next_rows`' target rows among `own`.
    target_rows: Vec<usize>,
}

impl Inputs {
    /// The inputs of a head that reads the transitions `own` (`d0` numbers per state).
    fn of_head(batch: &TrainBatch, rows: &td::NextRows, own: Vec<usize>, d0: usize) -> Inputs {
        let mut read = vec![false; batch.len()];
        own.iter().for_each(|&i| read[i] = true);
        let among = |v: &[usize]| -> Vec<usize> { v.iter().copied().filter(|&i| read[i]).collect() };
        let (online_rows, target_rows) = (among(&rows.online), among(&rows.target));
        Inputs {
            online: [
                gather(&batch.states, &own, d0),
                gather(&batch.next_states, &online_rows, d0),
            ]
            .concat(),
            target: gather(&batch.next_states, &target_rows, d0),
            own,
            online_rows,
            target_rows,
        }
    }
}

/// Rows `rows` of the row-major `v` (rows of `w` numbers), in that order.
fn gather(v: &[f32], rows: &[usize], w: usize) -> Vec<f32> {
    // Row copies, not a flattened iterator (which did not vectorise: 4% of an update).
    let mut out = Vec::with_capacity(rows.len() * w);
    for &i in rows {
        out.extend_from_slice(&v[i * w..(i + 1) * w]);
    }
    out
}

/// `compact`'s rows put back at `rows` of a `[bsz, w]` buffer; rows not run hold 0, which no
/// result reads (`td::next_rows`).
fn scatter(compact: &[f32], rows: &[usize], w: usize, bsz: usize) -> Vec<f32> {
    let mut out = vec![0f32; bsz * w];
    for (j, &i) in rows.iter().enumerate() {
        out[i * w..(i + 1) * w].copy_from_slice(&compact[j * w..(j + 1) * w]);
    }
    out
}

impl Native {
    /// Heads of `cfg`'s shape with weights drawn from `seed`, or all zero without one (for loading,
    /// which overwrites them: an actor loads a weight message every second).
    pub(super) fn init(cfg: NetConfig, seed: Option<u64>) -> Native {
        let d = dims(&cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(seed.unwrap_or(0));
        // He-uniform weights. Trained networks start their output biases uniform in [0, 1], one
        // draw per head and action, so untrained heads disagree across the whole range of true
        // values; priors use the ordinary ±1/√fan_in there.
        let init = |d: &[(usize, usize); LAYERS], rng: &mut ChaCha8Rng, out_bias: Option<(f32, f32)>| {
            let mut p = HeadParams::zeros(d);
            if seed.is_none() {
                return p;
            }
            for (l, &(i, _)) in d.iter().enumerate() {
                let last = l == LAYERS - 1;
                let wl = if last {
                    1.0 / (i as f32).sqrt()
                } else {
                    (6.0 / i as f32).sqrt()
                };
                p.w[l].iter_mut().for_each(|v| *v = rng.gen_range(-wl..wl));
                let bl = 1.0 / (i as f32).sqrt();
                let (lo, hi) = match out_bias {
                    Some(r) if last => r,
                    _ => (-bl, bl),
                };
                p.b[l].iter_mut().for_each(|v| *v = rng.gen_range(lo..hi));
            }
            p
        };
        // Priors come from their own stream, so switching them on leaves the trained networks'
        // initialisation unchanged.
        let mut prior_rng = ChaCha8Rng::seed_from_u64(seed.unwrap_or(0) ^ 0x9e37_79b9_7f4a_7c15);
        let pd = dims_h(&cfg, cfg.prior_hidden);
        let heads = (0..cfg.heads)
            .map(|_| {
                let prior = (cfg.prior_scale > 0.0).then(|| init(&pd, &mut prior_rng, None));
                Head::new(init(&d, &mut rng, Some((0.0, 1.0))), prior)
            })
            .collect();
        Native { cfg, heads }
    }

    /// All-zero heads of `cfg`'s shape, once the shape is checked.
    pub(super) fn zeros(cfg: NetConfig) -> Result<Native, NetError> {
        super::check_shape(&cfg)?;
        Ok(Native::init(cfg, None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Running each head on only the transitions it reads (`td::head_reads`) and the next states
    /// the target reads (`td::next_rows`) gives the TD errors and Q-values of every pair read, and
    /// the loss and gradient, of running it on the whole batch, to the bit, in each target mode,
    /// with terminals, next states where one action is allowed, and transitions no head keeps.
    #[test]
    fn skipping_rows_changes_no_bit() {
        use crate::td::TargetMode;
        let cfg = NetConfig {
            prior_scale: 0.3,
            ..super::super::tests::cfg()
        };
        let net = Native::init(cfg, Some(4));
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut batch = super::super::tests::batch(48, 2);
        // A third of the next states allow π_rb(s′) alone, the rest a few more actions.
        batch.next_allowed = (0..48)
            .map(|i| {
                let base = 1u16 << batch.next_baseline_actions[i];
                if i % 3 == 0 {
                    base
                } else {
                    base | rng.gen::<u16>() & 0xff
                }
            })
            .collect();
        // Head 3 keeps about four in five; three transitions are kept by no head.
        batch.masks = (0..48)
            .map(|i| {
                if i % 17 == 5 {
                    0
                } else {
                    (rng.gen::<u16>() & 0x3ff) | ((i % 5 != 0) as u16 * 8)
                }
            })
            .collect();
        let heads = cfg.heads;
        for mode in [TargetMode::Baseline, TargetMode::Double, TargetMode::Bounded] {
            let pass = Pass {
                cfg,
                mode,
                bounds: [0.0, 1.0],
                discounts: td::discounts(0.9, &batch.horizons, batch.len()),
            };
            let rows = td::next_rows(mode, &batch);
            assert!(rows.target.len() < batch.len(), "{mode:?}: the batch has terminals");
            let all: Vec<usize> = (0..batch.len()).collect();
            let own = td::head_rows(&batch.masks, 3, heads);
            assert!(own.len() < batch.len() && own.contains(&5), "{mode:?}: {own:?}");
            let full = td::NextRows {
                target: all.clone(),
                online: if mode.uses_online_next() {
                    all.clone()
                } else {
                    Vec::new()
                },
            };
            let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
            let run = |inputs: &Inputs| {
                let mut h = net.heads[3].clone();
                let s = h.learn(3, &pass, inputs, &batch);
                let g: Vec<u32> = h.grads.w.iter().chain(&h.grads.b).flat_map(|g| bits(g)).collect();
                let read = |v: &[f32]| -> Vec<u32> { own.iter().map(|&i| v[i].to_bits()).collect() };
                (read(&s.tds), s.loss.to_bits(), s.sq.to_bits(), read(&s.q_taken), g)
            };
            let d0 = cfg.obs_dim;
            assert_eq!(
                run(&Inputs::of_head(&batch, &rows, own.clone(), d0)),
                run(&Inputs::of_head(&batch, &full, all.clone(), d0)),
                "{mode:?}"
            );
        }
    }

    /// Leaving the masked-out transitions out of the backward pass gives the full pass's
    /// gradients to the bit (they only add exact zeros), for several masks and batch sizes.
    #[test]
    fn dropping_masked_rows_changes_no_bit() {
        let cfg = super::super::tests::cfg();
        let d = dims(&cfg);
        let net = Native::init(cfg, Some(3));
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (bsz, p_keep) in [(64, 0.8), (37, 0.5), (8, 0.1), (64, 1.0)] {
            let x: Vec<f32> = (0..bsz * cfg.obs_dim).map(|_| rng.gen()).collect();
            let mut acts: [Vec<f32>; LAYERS] = Default::default();
            head_forward(&net.heads[0].online, &d, &cfg.input_affine, &x, bsz, &mut acts);
            let keep: Vec<usize> = (0..bsz).filter(|_| rng.gen_bool(p_keep)).collect();
            let mut g = vec![0f32; bsz * cfg.n_actions];
            for &i in &keep {
                g[i * cfg.n_actions + rng.gen_range(0..cfg.n_actions)] = rng.gen_range(-1.0..1.0);
            }
            let (mut full, mut kept) = (net.heads[0].grads.clone(), net.heads[0].grads.clone());
            head_backward(&net.heads[0].online, &d, &acts, g.clone(), bsz, &mut full);
            backward_kept(&net.heads[0].online, &d, &acts, g.clone(), &keep, bsz, &mut kept);
            let bits = |h: &HeadParams| -> Vec<u32> { h.w.iter().chain(&h.b).flatten().map(|v| v.to_bits()).collect() };
            assert_eq!(bits(&full), bits(&kept), "batch {bsz}, {} rows kept", keep.len());
        }
    }
}
