//! The ensemble's checkpoint format: one safetensors file, tensors named by path
//! (`{prefix}.fc{1..4}.{weight,bias}`, weights `[E, in, out]`, biases `[E, out]`). One table,
//! [`PARTS`], says which prefixes exist and where each head keeps them; writing, the actors' weight
//! image and loading all read it.

use super::native::{Head, Native};
use super::{dims, dims_h, Engine, Ensemble, HeadParams, NetConfig, NetError, Parts, TrainConfig, LAYERS};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;

/// One group of tensors in a checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Part {
    Online,
    Target,
    AdamM,
    AdamV,
    /// The fixed prior networks (present only with `prior_scale > 0`, width `prior_hidden`).
    Prior,
}

/// Every part with its tensor-name prefix.
const PARTS: [(Part, &str); 5] = [
    (Part::Online, "online"),
    (Part::Target, "target"),
    (Part::AdamM, "adam_m"),
    (Part::AdamV, "adam_v"),
    (Part::Prior, "prior"),
];

impl Part {
    fn of(self, h: &Head) -> &HeadParams {
        match self {
            Part::Online => &h.online,
            Part::Target => &h.target,
            Part::AdamM => &h.m,
            Part::AdamV => &h.v,
            Part::Prior => h.prior.as_ref().expect("build() makes priors when prior_scale > 0"),
        }
    }

    fn of_mut(self, h: &mut Head) -> &mut HeadParams {
        match self {
            Part::Online => &mut h.online,
            Part::Target => &mut h.target,
            Part::AdamM => &mut h.m,
            Part::AdamV => &mut h.v,
            Part::Prior => h.prior.as_mut().expect("build() makes priors when prior_scale > 0"),
        }
    }

    /// Whether an image holding `parts` of a `cfg` network has this part.
    fn in_image(self, parts: Parts, cfg: &NetConfig) -> bool {
        match self {
            Part::Prior => cfg.prior_scale > 0.0,
            Part::Online => true,
            _ => parts == Parts::All,
        }
    }

    /// Layer shapes `(in, out)` of this part.
    fn dims(self, cfg: &NetConfig) -> [(usize, usize); LAYERS] {
        if self == Part::Prior {
            dims_h(cfg, cfg.prior_hidden)
        } else {
            dims(cfg)
        }
    }
}

fn name(prefix: &str, layer: usize, kind: &str) -> String {
    format!("{prefix}.fc{}.{kind}", layer + 1)
}

/// One tensor of a checkpoint: its name, shape, and where a native head keeps it.
pub(super) struct Entry {
    pub name: String,
    pub shape: Vec<usize>,
    part: Part,
    layer: usize,
    weight: bool,
}

impl Entry {
    /// Whether this tensor is trained (an online weight or bias, which Adam steps).
    pub fn trained(&self) -> bool {
        self.part == Part::Online
    }

    fn of<'h>(&self, p: &'h HeadParams) -> &'h [f32] {
        if self.weight {
            &p.w[self.layer]
        } else {
            &p.b[self.layer]
        }
    }
}

/// Every tensor an image of `parts` of a `cfg` network holds, in [`PARTS`] order, layers in order,
/// each layer's weight `[E, in, out]` before its bias `[E, out]`.
pub(super) fn names(cfg: &NetConfig, parts: Parts) -> Vec<Entry> {
    let mut out = Vec::new();
    for (part, prefix) in PARTS.into_iter().filter(|(p, _)| p.in_image(parts, cfg)) {
        for (l, &(i, o)) in part.dims(cfg).iter().enumerate() {
            for (weight, shape) in [(true, vec![cfg.heads, i, o]), (false, vec![cfg.heads, o])] {
                out.push(Entry {
                    name: name(prefix, l, if weight { "weight" } else { "bias" }),
                    shape,
                    part,
                    layer: l,
                    weight,
                });
            }
        }
    }
    out
}

impl Native {
    /// The tensors of `parts`, each the heads' values stacked.
    pub(super) fn image(&self, parts: Parts) -> Result<HashMap<String, Tensor>, NetError> {
        let mut map = HashMap::new();
        for en in names(&self.cfg, parts) {
            let v: Vec<f32> = self
                .heads
                .iter()
                .flat_map(|h| en.of(en.part.of(h)).iter().copied())
                .collect();
            map.insert(en.name.clone(), Tensor::from_vec(v, en.shape.as_slice(), &Device::Cpu)?);
        }
        Ok(map)
    }

    /// The last step's gradient, named as the online tensors.
    pub(super) fn grad_image(&self) -> Result<HashMap<String, Tensor>, NetError> {
        let mut map = HashMap::new();
        for en in names(&self.cfg, Parts::Online).into_iter().filter(Entry::trained) {
            let v: Vec<f32> = self
                .heads
                .iter()
                .flat_map(|h| en.of(&h.grads).iter().copied())
                .collect();
            map.insert(en.name.clone(), Tensor::from_vec(v, en.shape.as_slice(), &Device::Cpu)?);
        }
        Ok(map)
    }

    /// Heads holding `map`'s tensors of `parts`, each checked ([`checked`]). With
    /// [`Parts::Online`] the targets copy the online weights and the moments are zero.
    pub(super) fn from_map(cfg: NetConfig, map: &HashMap<String, Tensor>, parts: Parts) -> Result<Native, NetError> {
        let mut net = Native::zeros(cfg)?;
        for en in names(&cfg, parts) {
            let flat = checked(map, &en.name, &en.shape)?;
            let per = flat.len() / cfg.heads;
            for (h, chunk) in net.heads.iter_mut().zip(flat.chunks_exact(per)) {
                let hp = en.part.of_mut(h);
                let dst = if en.weight {
                    &mut hp.w[en.layer]
                } else {
                    &mut hp.b[en.layer]
                };
                dst.copy_from_slice(chunk);
            }
        }
        if parts == Parts::Online {
            for h in &mut net.heads {
                h.target = h.online.clone();
            }
        }
        Ok(net)
    }
}

impl Ensemble {
    /// All tensors by checkpoint name (every part of [`PARTS`] this network has).
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>, NetError> {
        self.backend().tensors(Parts::All)
    }

    /// Write weights, target and optimizer moments as one safetensors file (atomically).
    pub fn save(&self, path: &std::path::Path) -> Result<(), NetError> {
        let bad = |reason: String| NetError::Checkpoint {
            path: path.display().to_string(),
            reason,
        };
        let bytes = safetensors::serialize(self.tensors()?, None).map_err(|e| bad(e.to_string()))?;
        files::write_atomic(path, &bytes).map_err(|e| bad(e.to_string()))
    }

    /// Load a file written by [`save`](Self::save) (by either backend) onto the native backend;
    /// every tensor's presence, dtype and shape is checked against `cfg` before anything is built.
    pub fn load(
        cfg: NetConfig,
        train: TrainConfig,
        updates: u64,
        path: &std::path::Path,
    ) -> Result<Ensemble, NetError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| NetError::Checkpoint {
            path: p.clone(),
            reason: e.to_string(),
        })?;
        Ensemble::from_bytes(cfg, train, updates, &bytes, Parts::All).map_err(|e| match e {
            NetError::Checkpoint { reason, .. } => NetError::Checkpoint { path: p, reason },
            e => e,
        })
    }

    /// The online networks (and priors) alone as safetensors bytes: what an actor needs to act.
    pub fn online_to_bytes(&self) -> Result<Vec<u8>, NetError> {
        safetensors::serialize(self.backend().tensors(Parts::Online)?, None).map_err(|e| NetError::Checkpoint {
            path: "<memory>".into(),
            reason: e.to_string(),
        })
    }

    /// Rebuild from safetensors bytes holding `parts` (on the native backend); shapes and dtypes
    /// are checked against `cfg`. With [`Parts::Online`] the targets copy the online weights and
    /// the optimizer starts fresh.
    pub fn from_bytes(
        cfg: NetConfig,
        train: TrainConfig,
        updates: u64,
        bytes: &[u8],
        parts: Parts,
    ) -> Result<Ensemble, NetError> {
        let map = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
            .map_err(|e| bad(format!("not a readable safetensors file ({e})")))?;
        let native = Native::from_map(cfg, &map, parts)?;
        Ok(Ensemble::with_engine(cfg, train, updates, Engine::Native(native)))
    }
}

pub(super) fn bad(reason: String) -> NetError {
    NetError::Checkpoint {
        path: "<memory>".into(),
        reason,
    }
}

/// Tensor `name`'s values, once its presence, shape, dtype and finiteness are checked.
pub(super) fn checked(map: &HashMap<String, Tensor>, name: &str, shape: &[usize]) -> Result<Vec<f32>, NetError> {
    let t = map.get(name).ok_or_else(|| bad(format!("missing tensor {name}")))?;
    if t.dims() != shape || t.dtype() != DType::F32 {
        return Err(bad(format!(
            "tensor {name} has shape {:?} ({:?}), expected {shape:?} (f32)",
            t.dims(),
            t.dtype()
        )));
    }
    let flat = t.flatten_all()?.to_vec1::<f32>()?;
    // A NaN or infinite weight would act silently (argmax over NaN is arbitrary).
    if let Some(k) = flat.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!(
            "tensor {name} holds a non-finite value ({}) at index {k}",
            flat[k]
        )));
    }
    Ok(flat)
}
