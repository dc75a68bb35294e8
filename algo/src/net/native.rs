//! The native backend: each head's forward and backward passes written out over `matrixmultiply`
//! GEMMs (`kernels`), heads in parallel on rayon, and Adam as one fused loop over each head's
//! weights. The default, and on a CPU the fastest (README, "Learner backends").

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

    fn learn(&mut self, pass: &Pass, batch: &TrainBatch) -> Result<Learned, NetError> {
        use rayon::prelude::*;
        // A target that picks the next action online runs the online network on states and next
        // states in one pass.
        let both = if pass.mode.uses_online_next() {
            [batch.states.as_slice(), &batch.next_states].concat()
        } else {
            Vec::new()
        };
        let per_head: Vec<HeadStep> = self
            .heads
            .par_iter_mut()
            .enumerate()
            .map(|(e, h)| h.learn(e, pass, &both, batch))
            .collect();
        let sq = per_head.iter().map(|p| p.sq).sum();
        let mut out = Learned {
            sq,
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
            online,
        }
    }

    /// Forward, TD errors and backward for head `e` (`both`: states then next states, when the
    /// target picks the next action online).
    fn learn(&mut self, e: usize, pass: &Pass, both: &[f32], batch: &TrainBatch) -> HeadStep {
        let (cfg, bsz) = (&pass.cfg, batch.len());
        let (d, a_n, affine) = (dims(cfg), cfg.n_actions, &cfg.input_affine);
        // The states come first in `both`, so the stored layer inputs the backward pass reads
        // are their rows.
        let (mut q, mut qo) = if pass.mode.uses_online_next() {
            let mut q = head_forward(&self.online, &d, affine, both, 2 * bsz, &mut self.acts);
            let qo = q.split_off(bsz * a_n);
            (q, Some(qo))
        } else {
            let q = head_forward(&self.online, &d, affine, &batch.states, bsz, &mut self.acts);
            (q, None)
        };
        let mut scratch: [Vec<f32>; LAYERS] = Default::default();
        let mut qt = head_forward(&self.target, &d, affine, &batch.next_states, bsz, &mut scratch);
        // The prior is part of every Q the head reports (online and target alike); the
        // gradient below flows only into the trained network.
        if let Some(p) = self.prior.as_ref() {
            let pd = dims_h(cfg, cfg.prior_hidden);
            let ps = head_forward(p, &pd, affine, &batch.states, bsz, &mut scratch);
            let pn = head_forward(p, &pd, affine, &batch.next_states, bsz, &mut scratch);
            let k = cfg.prior_scale;
            q.iter_mut().zip(&ps).for_each(|(v, p)| *v += k * p);
            qt.iter_mut().zip(&pn).for_each(|(v, p)| *v += k * p);
            if let Some(qo) = qo.as_mut() {
                qo.iter_mut().zip(&pn).for_each(|(v, p)| *v += k * p);
            }
        }
        let hq = td::HeadQ {
            q: &q,
            target_next: &qt,
            online_next: qo.as_deref(),
        };
        let td::HeadLoss { tds, loss, grad: g } =
            td::head_loss(e, a_n, pass.mode, pass.bounds, &pass.discounts, batch, &hq);
        let acts = std::mem::take(&mut self.acts);
        let keep: Vec<usize> = (0..bsz).filter(|&i| batch.masks[i] >> e & 1 == 1).collect();
        backward_kept(&self.online, &d, &acts, &g, &keep, bsz, &mut self.grads);
        self.acts = acts;
        let sq: f64 = self.grads.w.iter().chain(&self.grads.b).map(|g| sum_sq(g)).sum();
        let q_taken = batch
            .actions
            .iter()
            .enumerate()
            .map(|(i, &a)| q[i * a_n + a as usize])
            .collect();
        HeadStep { tds, loss, sq, q_taken }
    }

    /// Adam on the online weights with the clipped gradient, then target ← target + τ·(online − target).
    fn adam(&mut self, a: &Adam) {
        let Head {
            online,
            target,
            m,
            v,
            grads,
            ..
        } = self;
        for (((p, m), v), g) in online
            .w
            .iter_mut()
            .chain(online.b.iter_mut())
            .zip(m.w.iter_mut().chain(m.b.iter_mut()))
            .zip(v.w.iter_mut().chain(v.b.iter_mut()))
            .zip(grads.w.iter().chain(grads.b.iter()))
        {
            for (((p, m), v), g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                let g = g * a.scale;
                // Where a gradient is exactly zero (a dead unit) the moments decay
                // geometrically through the subnormal floats, which x86 computes in microcode:
                // in real training that made this loop three times slower than on random data.
                // Below MOMENT_FLOOR a moment moves no weight (lr·m/(√v + ε) < 1e-25), so it
                // is set to zero instead.
                let mn = a.b1 * *m + (1.0 - a.b1) * g;
                let vn = a.b2 * *v + (1.0 - a.b2) * g * g;
                *m = if mn.abs() < MOMENT_FLOOR { 0.0 } else { mn };
                *v = if vn < MOMENT_FLOOR { 0.0 } else { vn };
                *p -= a.lr_t * *m / (v.sqrt() + a.eps);
            }
        }
        if a.tau > 0.0 {
            for (t, p) in target
                .w
                .iter_mut()
                .chain(target.b.iter_mut())
                .zip(online.w.iter().chain(&online.b))
            {
                for (t, p) in t.iter_mut().zip(p) {
                    *t += a.tau * (p - *t);
                }
            }
        }
    }
}

/// The backward pass over the transitions head `e`'s bootstrap mask keeps (`keep`, of `bsz`). A
/// transition outside the mask has an all-zero gradient row, so leaving it out of the backward
/// GEMMs drops exact zeros and changes no bit of the result (`dropping_masked_rows_changes_no_bit`)
/// while saving a fifth of the backward work at p = 0.8.
fn backward_kept(
    p: &HeadParams,
    d: &[(usize, usize); LAYERS],
    acts: &[Vec<f32>; LAYERS],
    g: &[f32],
    keep: &[usize],
    bsz: usize,
    grads: &mut HeadParams,
) {
    if keep.len() == bsz {
        return head_backward(p, d, acts, g.to_vec(), bsz, grads);
    }
    if keep.is_empty() {
        grads.w.iter_mut().chain(grads.b.iter_mut()).for_each(|v| v.fill(0.0));
        return;
    }
    let a_n = d[LAYERS - 1].1;
    let pick = |v: &[f32], w: usize| -> Vec<f32> {
        keep.iter()
            .flat_map(|&i| v[i * w..(i + 1) * w].iter().copied())
            .collect()
    };
    let kept: [Vec<f32>; LAYERS] = std::array::from_fn(|l| pick(&acts[l], d[l].0));
    head_backward(p, d, &kept, pick(g, a_n), keep.len(), grads);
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
            backward_kept(&net.heads[0].online, &d, &acts, &g, &keep, bsz, &mut kept);
            let bits = |h: &HeadParams| -> Vec<u32> { h.w.iter().chain(&h.b).flatten().map(|v| v.to_bits()).collect() };
            assert_eq!(bits(&full), bits(&kept), "batch {bsz}, {} rows kept", keep.len());
        }
    }
}
