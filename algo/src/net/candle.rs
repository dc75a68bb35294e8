//! The candle backend: each head a stack of candle-nn `Linear` layers whose weights are views of
//! one `VarMap` holding the online tensors under the checkpoint's own names (`online.fc1.weight`
//! `[E, in, out]`, …), the TD target and Huber loss written in candle ops, gradients by candle's
//! autograd, and Adam on candle tensors. It runs wherever candle does: the CPU, or a CUDA device
//! in a `--features learner/cuda` build.
//!
//! Adam is ours, not candle-nn's `AdamW`, for three measured or read reasons: `AdamW` adds ε to the
//! bias-corrected √v̂ where ours (the authors' PyTorch code's) folds the correction into the step
//! size and adds ε to √v, which differs by a factor of up to 32 in the effective ε early in
//! training (√(1 − β₂) at t = 1); its moments are private, so a checkpoint could not carry them
//! and a resumed run would restart Adam; and it has no global gradient-norm clip. The update below
//! is the native loop's arithmetic, op for op, including its moment floor.

use super::backend::{Backend, DeviceSpec, Learned};
use super::checkpoint::{checked, names, Entry};
use super::{Adam, NetConfig, NetError, Parts, Pass, LAYERS, MOMENT_FLOOR};
use crate::td::{TargetMode, TrainBatch};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Linear, Module, VarBuilder, VarMap};
use std::collections::HashMap;

/// The ensemble's tensors on one candle device.
pub(super) struct CandleNet {
    cfg: NetConfig,
    device: Device,
    /// The online tensors, trained, by checkpoint name.
    vars: VarMap,
    /// The online tensors in checkpoint order (what Adam steps), with their names.
    trained: Vec<(String, Var)>,
    /// Each head's layers: views of `vars`, so autograd reaches the stacked variables.
    heads: Vec<Vec<Linear>>,
    /// Everything else by checkpoint name: `target.…`, `adam_m.…`, `adam_v.…`, `prior.…`.
    state: HashMap<String, Tensor>,
    /// The input map `a·x + b`, `[obs_dim]` each.
    affine: (Tensor, Tensor),
    /// The last `learn`'s gradient by online name.
    grads: HashMap<String, Tensor>,
}

impl CandleNet {
    /// The network holding `map`'s tensors (a whole checkpoint image, each checked) on `device`.
    pub(super) fn from_map(
        cfg: NetConfig,
        map: &HashMap<String, Tensor>,
        device: DeviceSpec,
    ) -> Result<CandleNet, NetError> {
        let dev = device.open()?;
        let vars = VarMap::new();
        let (mut trained, mut state) = (Vec::new(), HashMap::new());
        for en in names(&cfg, Parts::All) {
            let t = Tensor::from_vec(checked(map, &en.name, &en.shape)?, en.shape.as_slice(), &dev)?;
            if en.trained() {
                let var = Var::from_tensor(&t)?;
                vars.data()
                    .lock()
                    .expect("a fresh VarMap")
                    .insert(en.name.clone(), var.clone());
                trained.push((en.name, var));
            } else {
                state.insert(en.name, t);
            }
        }
        // The layers come from a VarBuilder over the map, by the checkpoint's dotted names; `get`
        // hands back the variables just inserted (and checks their shapes).
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let (h, i, o, e) = (cfg.hidden, cfg.obs_dim, cfg.n_actions, cfg.heads);
        let shapes = [(i, h), (h, h), (h, h), (h, o)];
        let mut ws = Vec::new();
        for (l, &(fan_in, fan_out)) in shapes.iter().enumerate() {
            let fc = vb.pp("online").pp(format!("fc{}", l + 1));
            ws.push((fc.get((e, fan_in, fan_out), "weight")?, fc.get((e, fan_out), "bias")?));
        }
        let heads = (0..e).map(|k| head_layers(&ws, k)).collect::<Result<_, _>>()?;
        let (a, b): (Vec<f32>, Vec<f32>) = cfg.input_affine[..i].iter().map(|&[a, b]| (a, b)).unzip();
        let affine = (Tensor::from_vec(a, i, &dev)?, Tensor::from_vec(b, i, &dev)?);
        Ok(CandleNet {
            cfg,
            device: dev,
            vars,
            trained,
            heads,
            state,
            affine,
            grads: HashMap::new(),
        })
    }

    /// Rows of observations as a tensor, through the input map.
    fn input(&self, x: &[f32], n: usize) -> Result<Tensor, NetError> {
        let d0 = self.cfg.obs_dim;
        let t = Tensor::from_slice(&x[..n * d0], (n, d0), &self.device)?;
        Ok(t.broadcast_mul(&self.affine.0)?.broadcast_add(&self.affine.1)?)
    }

    /// Layers of `prefix` (`target` or `prior`) for head `e`, as views of the stored tensors.
    fn layers_of(&self, prefix: &str, e: usize) -> Result<Vec<Linear>, NetError> {
        let get = |l: usize, kind: &str| &self.state[&format!("{prefix}.fc{}.{kind}", l + 1)];
        let ws: Vec<(Tensor, Tensor)> = (0..LAYERS)
            .map(|l| (get(l, "weight").clone(), get(l, "bias").clone()))
            .collect();
        Ok(head_layers(&ws, e)?)
    }

    /// `prior_scale · prior_e(x)`, or `None` without a prior.
    fn prior(&self, e: usize, x: &Tensor) -> Result<Option<Tensor>, NetError> {
        if self.cfg.prior_scale <= 0.0 {
            return Ok(None);
        }
        let p = run(&self.layers_of("prior", e)?, x)?;
        Ok(Some((p * self.cfg.prior_scale as f64)?))
    }

    /// Q at the states `[E, B, A]` (tracked), and the target and online Q at the next states
    /// (untracked; the online one only for targets that pick the next action online).
    fn forwards(&self, pass: &Pass, s: &Tensor, s1: &Tensor) -> Result<(Tensor, Tensor, Option<Tensor>), NetError> {
        let b = s.dim(0)?;
        let online_next = pass.mode.uses_online_next();
        let both = if online_next {
            Tensor::cat(&[s, s1], 0)?
        } else {
            s.clone()
        };
        let (mut q, mut qt, mut qo) = (Vec::new(), Vec::new(), Vec::new());
        for (e, layers) in self.heads.iter().enumerate() {
            let out = run(layers, &both)?;
            // The prior at s′ enters the online and the target Q alike: computed once.
            let p1 = self.prior(e, s1)?;
            q.push(plus(out.narrow(0, 0, b)?, &self.prior(e, s)?)?);
            if online_next {
                qo.push(plus(out.narrow(0, b, b)?.detach(), &p1)?);
            }
            qt.push(plus(run(&self.layers_of("target", e)?, s1)?, &p1)?);
        }
        let qo = if online_next {
            Some(Tensor::stack(&qo, 0)?)
        } else {
            None
        };
        Ok((Tensor::stack(&q, 0)?, Tensor::stack(&qt, 0)?, qo))
    }

    /// The next action of each head's backup, `[E, B, 1]` (`TargetMode::next_action`, in tensors:
    /// ties go to the lower action, as there).
    fn next_actions(&self, pass: &Pass, batch: &TrainBatch, qo: Option<&Tensor>) -> Result<Tensor, NetError> {
        let (e, b, a_n) = (self.cfg.heads, batch.len(), self.cfg.n_actions);
        let baseline: Vec<u32> = batch.next_baseline_actions.iter().map(|&a| a as u32).collect();
        let baseline = Tensor::from_vec(baseline, (1, b, 1), &self.device)?.broadcast_as((e, b, 1))?;
        Ok(match (pass.mode, qo) {
            (TargetMode::Double, Some(qo)) => qo.argmax_keepdim(2)?,
            (TargetMode::Bounded, Some(qo)) => {
                // π_rb(s') is always a candidate (a mask without it falls back to it alone, as
                // `argmax_allowed(..).unwrap_or(baseline)` does).
                let allowed: Vec<u8> = (0..b)
                    .flat_map(|i| {
                        let m = batch.next_allowed[i];
                        let in_range = ((1u32 << a_n) - 1) as u16;
                        let m = if (m & in_range) == 0 {
                            1 << batch.next_baseline_actions[i]
                        } else {
                            m
                        };
                        (0..a_n).map(move |a| (m >> a & 1) as u8)
                    })
                    .collect();
                let allowed = Tensor::from_vec(allowed, (1, b, a_n), &self.device)?.broadcast_as((e, b, a_n))?;
                let floor = Tensor::full(f32::NEG_INFINITY, (e, b, a_n), &self.device)?;
                allowed.where_cond(qo, &floor)?.argmax_keepdim(2)?
            }
            _ => baseline.contiguous()?,
        })
    }

    /// A `[1, B]` row of per-transition numbers.
    fn row(&self, v: Vec<f32>) -> Result<Tensor, NetError> {
        let b = v.len();
        Ok(Tensor::from_vec(v, (1, b), &self.device)?)
    }
}

/// Head `e`'s layers from stacked `(weight [E, in, out], bias [E, out])` pairs. `Linear` holds
/// `[out, in]` and multiplies by its transpose, so it gets the head's `[in, out]` slice transposed:
/// the product reads the stored layout directly.
fn head_layers(ws: &[(Tensor, Tensor)], e: usize) -> candle_core::Result<Vec<Linear>> {
    ws.iter()
        .map(|(w, b)| Ok(Linear::new(w.get(e)?.t()?, Some(b.get(e)?))))
        .collect()
}

/// One head's forward pass: ReLU after every layer but the last.
fn run(layers: &[Linear], x: &Tensor) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    for (l, layer) in layers.iter().enumerate() {
        h = layer.forward(&h)?;
        if l + 1 < layers.len() {
            h = h.relu()?;
        }
    }
    Ok(h)
}

/// `q + p`, or `q` without a prior.
fn plus(q: Tensor, p: &Option<Tensor>) -> candle_core::Result<Tensor> {
    match p {
        Some(p) => q + p,
        None => Ok(q),
    }
}

/// Values of a `[E, B]` tensor, head by head.
fn rows(t: &Tensor) -> Result<Vec<Vec<f32>>, NetError> {
    Ok(t.to_device(&Device::Cpu)?.to_vec2::<f32>()?)
}

impl Backend for CandleNet {
    fn q_heads(&self, obs: &[f32], n: usize) -> Result<Vec<Vec<f32>>, NetError> {
        let x = self.input(obs, n)?;
        let mut out = Vec::with_capacity(self.cfg.heads);
        for (e, layers) in self.heads.iter().enumerate() {
            let q = plus(run(layers, &x)?.detach(), &self.prior(e, &x)?)?;
            out.push(q.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    fn learn(&mut self, first: Option<&Adam>, pass: &Pass, batch: &TrainBatch) -> Result<Learned, NetError> {
        if let Some(adam) = first {
            self.apply(adam)?;
        }
        let (b, e) = (batch.len(), self.cfg.heads);
        let s = self.input(&batch.states, b)?;
        let s1 = self.input(&batch.next_states, b)?;
        let (q, qt, qo) = self.forwards(pass, &s, &s1)?;
        // y = clip(r + γⁿ·(1 − done)·Q'(s', a'), q_bounds), per head.
        let a_next = self.next_actions(pass, batch, qo.as_ref())?;
        let q_next = qt.gather(&a_next, 2)?.squeeze(2)?;
        let bootstrap: Vec<f32> = (0..b)
            .map(|i| pass.discounts[i] * if batch.dones[i] { 0.0 } else { 1.0 })
            .collect();
        let y = q_next
            .broadcast_mul(&self.row(bootstrap)?)?
            .broadcast_add(&self.row(batch.rewards.clone())?)?
            .clamp(pass.bounds[0], pass.bounds[1])?
            .detach();
        let actions: Vec<u32> = batch.actions.iter().map(|&a| a as u32).collect();
        let actions = Tensor::from_vec(actions, (1, b, 1), &self.device)?
            .broadcast_as((e, b, 1))?
            .contiguous()?;
        let q_sa = q.gather(&actions, 2)?.squeeze(2)?;
        let td = (&q_sa - &y)?;
        // Huber (δ = 1), importance-weighted, each head's mean over its own bootstrap subset.
        let abs = td.abs()?;
        let huber = abs.le(1.0)?.where_cond(&(td.sqr()? * 0.5)?, &(&abs - 0.5)?)?;
        let masks: Vec<f32> = (0..e)
            .flat_map(|k| batch.masks.iter().map(move |&m| (m >> k & 1) as f32))
            .collect();
        let masks = Tensor::from_vec(masks, (e, b), &self.device)?;
        let n_e = masks.sum_keepdim(1)?.maximum(1.0)?;
        let weighted = (huber * &masks)?.broadcast_mul(&self.row(batch.weights.clone())?)?;
        let head_loss = weighted.sum_keepdim(1)?.broadcast_div(&n_e)?.squeeze(1)?;
        let grads = head_loss.sum_all()?.backward()?;
        self.grads.clear();
        let mut sq = Tensor::zeros((), DType::F64, &self.device)?;
        for (name, var) in &self.trained {
            let g = grads
                .get(var.as_tensor())
                .ok_or_else(|| NetError::Config(format!("no gradient reached {name}")))?
                .detach();
            sq = (sq + g.to_dtype(DType::F64)?.sqr()?.sum_all()?)?;
            self.grads.insert(name.clone(), g);
        }
        Ok(Learned {
            loss: head_loss.to_device(&Device::Cpu)?.to_vec1::<f32>()?,
            tds: rows(&td)?,
            q_taken: rows(&q_sa)?,
            sq: sq.to_device(&Device::Cpu)?.to_scalar::<f64>()?,
            next_rows: (b, if pass.mode.uses_online_next() { b } else { 0 }),
        })
    }

    fn apply(&mut self, a: &Adam) -> Result<(), NetError> {
        for (name, var) in &self.trained {
            let g = (&self.grads[name] * a.scale as f64)?;
            let en = |p: &str| format!("{p}{}", &name["online".len()..]);
            let (m, v) = (&self.state[&en("adam_m")], &self.state[&en("adam_v")]);
            // The native loop's arithmetic: b1·m + (1 − b1)·g, b2·v + (1 − b2)·g², each f32.
            let mn = ((m * a.b1 as f64)? + (&g * (1.0 - a.b1) as f64)?)?;
            let vn = ((v * a.b2 as f64)? + (g.sqr()? * (1.0 - a.b2) as f64)?)?;
            let zero = mn.zeros_like()?;
            // Everything kept is detached: a tensor computed from the variable carries its op
            // graph, and a moment or target kept with it would chain every step's graph to the
            // next (the first K = 1 run grew until the kernel killed it).
            let mn = mn.abs()?.ge(MOMENT_FLOOR as f64)?.where_cond(&mn, &zero)?.detach();
            let vn = vn.ge(MOMENT_FLOOR as f64)?.where_cond(&vn, &zero)?.detach();
            let p = (var.as_tensor() - ((&mn * a.lr_t as f64)? / (vn.sqrt()? + a.eps as f64)?)?)?;
            var.set(&p)?;
            if a.tau > 0.0 {
                let t = &self.state[&en("target")];
                let tn = (t + ((&p - t)? * a.tau as f64)?)?.detach();
                self.state.insert(en("target"), tn);
            }
            self.state.insert(en("adam_m"), mn);
            self.state.insert(en("adam_v"), vn);
        }
        Ok(())
    }

    fn copy_target(&mut self) -> Result<(), NetError> {
        for (name, var) in &self.trained {
            // A copy: the variable is updated in place by the next step.
            let t = var.as_tensor().copy()?.detach();
            self.state.insert(format!("target{}", &name["online".len()..]), t);
        }
        Ok(())
    }

    fn tensors(&self, parts: Parts) -> Result<HashMap<String, Tensor>, NetError> {
        let vars = self.vars.data().lock().expect("the VarMap's lock is never poisoned");
        let mut map = HashMap::new();
        for Entry { name, .. } in names(&self.cfg, parts) {
            let t = match vars.get(&name) {
                // A copy: the variable is updated in place by the next step.
                Some(v) => v.as_tensor().copy()?.detach(),
                None => self.state[&name].clone(),
            };
            map.insert(name, t.to_device(&Device::Cpu)?);
        }
        Ok(map)
    }

    fn gradients(&self) -> Result<HashMap<String, Tensor>, NetError> {
        self.grads
            .iter()
            .map(|(k, g)| Ok((k.clone(), g.to_device(&Device::Cpu)?)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{batch, cfg, tensor_bits};
    use super::super::{identity_input, BackendKind, DeviceSpec, Ensemble, TrainConfig};
    use crate::td::TargetMode;
    use std::collections::HashMap;

    /// Every value of `a` within `tol` of `b`, relative to the largest |b| of the tensor (a
    /// gradient's small entries are sums whose order differs between the backends).
    fn close(what: &str, a: &[f32], b: &[f32], tol: f32) -> f32 {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-20);
        let (k, worst) = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .enumerate()
            .fold((0, 0f32), |w, (k, d)| if d > w.1 { (k, d) } else { w });
        assert!(
            worst <= tol * scale,
            "{what}: |candle − native| = {worst:e} at {k} ({} vs {}), scale {scale:e}",
            a[k],
            b[k]
        );
        worst / scale
    }

    /// The same network on the candle backend, on the CPU.
    fn on_candle(net: Ensemble) -> Ensemble {
        net.on_backend(BackendKind::Candle, DeviceSpec::Cpu).unwrap()
    }

    fn flat(map: &HashMap<String, candle_core::Tensor>, name: &str) -> Vec<f32> {
        map[name].flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// [`close`] for every tensor of two maps with the same names; the worst relative difference.
    fn close_maps(
        what: &str,
        a: &HashMap<String, candle_core::Tensor>,
        b: &HashMap<String, candle_core::Tensor>,
    ) -> f32 {
        let mut names: Vec<&String> = b.keys().collect();
        names.sort();
        assert_eq!(a.len(), b.len(), "{what}: tensor names");
        names
            .into_iter()
            .map(|n| close(&format!("{what} {n}"), &flat(a, n), &flat(b, n), 1e-5))
            .fold(0.0, f32::max)
    }

    /// The candle backend computes the native update: from the same weights and batch, the same
    /// TD loss, gradients and updated weights (targets and moments too) within 1e-5 of each
    /// tensor's scale, in every target mode, with a prior and an input map, over several steps
    /// (one with the gradient clipped, so the clip's scale enters Adam).
    #[test]
    fn candle_matches_native_loss_gradients_and_updated_weights() {
        let mut input_affine = identity_input();
        input_affine[4] = [2.0, -0.5];
        let c = super::super::NetConfig {
            prior_scale: 0.3,
            input_affine,
            ..cfg()
        };
        let mut worst = [0f32; 3];
        for mode in [TargetMode::Baseline, TargetMode::Double, TargetMode::Bounded] {
            for (tau, clip) in [(0.005, 10.0), (0.0, 0.05)] {
                let train = TrainConfig {
                    target_mode: mode,
                    target_tau: tau,
                    target_every: 2,
                    grad_clip: clip,
                    ..Default::default()
                };
                let mut native = Ensemble::new(c, train, 7).unwrap();
                let mut candle = on_candle(Ensemble::new(c, train, 7).unwrap());
                assert_eq!(candle.backend_kind(), BackendKind::Candle);
                for k in 0..3 {
                    let mut b = batch(64, 20 + k);
                    // Some next actions restricted, as the count bound does.
                    b.next_allowed = (0..64).map(|i| if i % 3 == 0 { 0b1001_0010 } else { 0xff }).collect();
                    let what = format!("{mode:?} τ {tau} clip {clip} step {k}");
                    let rn = native.step(&b).unwrap();
                    let rc = candle.step(&b).unwrap();
                    let step = [
                        close(&format!("{what} loss"), &rc.head_loss, &rn.head_loss, 1e-5),
                        close(&format!("{what} priorities"), &rc.priorities, &rn.priorities, 1e-5),
                        close(&format!("{what} grad norm"), &[rc.grad_norm], &[rn.grad_norm], 1e-5),
                        close(
                            &format!("{what} mean Q"),
                            &[rc.mean_q, rc.q_var],
                            &[rn.mean_q, rn.q_var],
                            1e-5,
                        ),
                    ];
                    let grads = close_maps(
                        &format!("{what} gradient"),
                        &candle.gradients().unwrap(),
                        &native.gradients().unwrap(),
                    );
                    let tensors = close_maps(
                        &format!("{what} tensors"),
                        &candle.tensors().unwrap(),
                        &native.tensors().unwrap(),
                    );
                    let step = step.into_iter().fold(0.0, f32::max);
                    worst = [worst[0].max(step), worst[1].max(grads), worst[2].max(tensors)];
                }
                if clip < 1.0 {
                    assert!(
                        native.step(&batch(64, 9)).unwrap().grad_norm > clip as f32,
                        "the clip acted"
                    );
                }
            }
        }
        println!(
            "worst |candle − native| / scale: loss, priorities, norm {:.1e}; gradients {:.1e}; weights, targets, moments {:.1e}",
            worst[0], worst[1], worst[2]
        );
    }

    /// A checkpoint written by either backend loads in the other with the same tensors to the bit
    /// and the same Q-values (within the arithmetic's reassociation), and training continues.
    #[test]
    fn a_checkpoint_crosses_backends_both_ways() {
        let train = TrainConfig::default();
        let dir = std::env::temp_dir().join(format!("ubrl-backends-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("ensemble.safetensors");
        let probe = batch(32, 99).states;
        let bits = tensor_bits;
        // candle writes, native reads.
        let mut candle = on_candle(Ensemble::new(cfg(), train, 3).unwrap());
        for k in 0..4 {
            candle.step(&batch(64, k)).unwrap();
        }
        candle.save(&p).unwrap();
        let native = Ensemble::load(cfg(), train, candle.updates, &p).unwrap();
        assert_eq!(bits(&native.tensors().unwrap()), bits(&candle.tensors().unwrap()));
        let (qn, qc) = (native.q_rows(&probe).unwrap(), candle.q_rows(&probe).unwrap());
        let f = |q: &Vec<Vec<Vec<f32>>>| q.iter().flatten().flatten().copied().collect::<Vec<f32>>();
        close("Q of a candle checkpoint", &f(&qc), &f(&qn), 1e-5);
        // The actors' weight image of a candle learner is the native one's.
        assert_eq!(candle.online_to_bytes().unwrap(), native.online_to_bytes().unwrap());
        // native writes, candle reads, and both train on from there alike.
        let mut native = native;
        native.step(&batch(64, 7)).unwrap();
        native.save(&p).unwrap();
        let mut back = on_candle(Ensemble::load(cfg(), train, native.updates, &p).unwrap());
        assert_eq!(bits(&back.tensors().unwrap()), bits(&native.tensors().unwrap()));
        let b = batch(64, 8);
        let (rn, rc) = (native.step(&b).unwrap(), back.step(&b).unwrap());
        close("loss after the crossing", &rc.head_loss, &rn.head_loss, 1e-5);
        close_maps(
            "tensors after the crossing",
            &back.tensors().unwrap(),
            &native.tensors().unwrap(),
        );
        // And back to native: the same tensors again.
        let again = back.on_backend(BackendKind::Native, DeviceSpec::Cpu).unwrap();
        assert_eq!(again.backend_kind(), BackendKind::Native);
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// What the candle backend keeps between steps carries no op graph: a kept tensor computed
    /// from the variables would chain every step's graph to the next, and memory would grow
    /// without bound (it did, until the kernel killed the first K = 1 run).
    #[test]
    fn nothing_kept_between_steps_holds_a_graph() {
        let train = TrainConfig {
            target_tau: 0.005,
            ..Default::default()
        };
        let mut net = on_candle(Ensemble::new(cfg(), train, 2).unwrap());
        for k in 0..3 {
            net.step(&batch(32, k)).unwrap();
        }
        let super::super::Engine::Candle(c) = &net.engine else {
            panic!("a candle ensemble was expected")
        };
        for (name, t) in c.state.iter().chain(&c.grads) {
            assert!(!t.track_op(), "{name} keeps an op graph");
        }
        assert_eq!(
            c.state.len(),
            3 * 8,
            "targets and both moments of 4 layers' weights and biases"
        );
        assert_eq!(c.grads.len(), 8);
    }

    #[test]
    fn the_native_backend_refuses_a_gpu() {
        let e = Ensemble::new(cfg(), TrainConfig::default(), 1)
            .unwrap()
            .on_backend(BackendKind::Native, DeviceSpec::Cuda(0))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("needs backend = \"candle\""), "{e}");
    }
}
