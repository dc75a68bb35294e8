//! The one interface the ensemble's arithmetic sits behind, and the run config's two settings that
//! pick it: `backend = "native" | "candle"` and `device = "cpu" | "cuda:N"`. A backend runs the
//! forward passes of all heads, the TD loss and its gradient, and the optimiser step, and hands
//! its tensors out by checkpoint name; everything else of an update (the gradient-norm clip,
//! Adam's constants, the target schedule, priorities and diagnostics) is `Ensemble::step`'s, once.
//!
//! **Invariant**: both backends hold the same tensors under the same names (`checkpoint::names`),
//! so a checkpoint, a weight broadcast or a switch of backend is a copy of that map, and a stage
//! written by either loads in the other, in `eval` and in Python.

use super::{Adam, NetError, Parts, Pass};
use crate::td::TrainBatch;
use candle_core::Tensor;
use std::collections::HashMap;

/// What a backend computes; `Ensemble` holds one.
pub(super) trait Backend: Send + Sync {
    /// Q-values of every head, prior included, at `n` rows of `obs`: `[E][n·A]`.
    fn q_heads(&self, obs: &[f32], n: usize) -> Result<Vec<Vec<f32>>, NetError>;
    /// Forward passes, TD errors, every head's loss and its gradient, which the backend keeps for
    /// [`apply`](Self::apply). `first`, if given, is the previous update's optimizer step, not yet
    /// applied: the backend applies it before this pass reads the weights, exactly as
    /// [`apply`](Self::apply) would (the native backend head by head, in the task that then runs
    /// the head's passes).
    fn learn(&mut self, first: Option<&Adam>, pass: &Pass, batch: &TrainBatch) -> Result<Learned, NetError>;
    /// Adam on the online weights with the last gradient times `adam.scale`, then the Polyak target.
    fn apply(&mut self, adam: &Adam) -> Result<(), NetError>;
    /// target ← online (the hard copy every `target_every` updates).
    fn copy_target(&mut self) -> Result<(), NetError>;
    /// The tensors of `parts` by checkpoint name, on the CPU.
    fn tensors(&self, parts: Parts) -> Result<HashMap<String, Tensor>, NetError>;
    /// The last [`learn`](Self::learn)'s gradient (before the clip), named as the online tensors.
    fn gradients(&self) -> Result<HashMap<String, Tensor>, NetError>;
}

/// What [`Backend::learn`] yields, head by head.
#[derive(Clone, Debug, Default)]
pub(super) struct Learned {
    /// Each head's importance-weighted Huber loss over its bootstrap subset.
    pub loss: Vec<f32>,
    /// Q(s, a) − y, `[E][B]`. Only the pairs `td::head_reads` are read; a backend may leave the
    /// others uncomputed (the native backend holds NaN there).
    pub tds: Vec<Vec<f32>>,
    /// Q(s, a) of the batch's actions, `[E][B]`, read as `tds` is.
    pub q_taken: Vec<Vec<f32>>,
    /// Σ gradient² over every head and tensor (the global norm's square).
    pub sq: f64,
    /// Next states the (target, online) networks ran on, per head (`td::next_rows`, or the whole
    /// batch for a backend that runs every row).
    pub next_rows: (usize, usize),
}

/// Which arithmetic the learner's ensemble runs on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// Hand-written kernels over `gemm` and `matrixmultiply` (the CPU's fastest).
    #[default]
    Native,
    /// candle-nn layers, candle autograd, on the CPU or a CUDA device.
    Candle,
}

impl std::str::FromStr for BackendKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "native" => Ok(BackendKind::Native),
            "candle" => Ok(BackendKind::Candle),
            _ => Err(format!("unknown backend {s:?} (native or candle)")),
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            BackendKind::Native => "native",
            BackendKind::Candle => "candle",
        })
    }
}

/// Where the candle backend runs: `cpu` or `cuda:N`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    #[default]
    Cpu,
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "cpu" {
            return Ok(DeviceSpec::Cpu);
        }
        match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) if n < 64 => Ok(DeviceSpec::Cuda(n)),
            _ => Err(format!("unknown device {s:?} (cpu or cuda:N, N an ordinal below 64)")),
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// The candle device, or why this build cannot open it.
    pub fn open(self) -> Result<candle_core::Device, NetError> {
        match self {
            DeviceSpec::Cpu => Ok(candle_core::Device::Cpu),
            DeviceSpec::Cuda(_) if !cfg!(feature = "cuda") => Err(NetError::Config(format!(
                "device {self} needs a build with CUDA: cargo build --release --features learner/cuda \
                 (this build has none)"
            ))),
            DeviceSpec::Cuda(n) => candle_core::Device::new_cuda(n)
                .map_err(|e| NetError::Config(format!("cannot open device {self}: {e}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_and_backends_parse_and_refuse_clearly() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda:1".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(1)));
        assert_eq!(DeviceSpec::Cuda(3).to_string(), "cuda:3");
        for bad in ["gpu", "cuda", "cuda:", "cuda:-1", "cuda:99", "CPU", ""] {
            let e = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(e.contains("unknown device"), "{bad}: {e}");
        }
        assert_eq!("candle".parse::<BackendKind>(), Ok(BackendKind::Candle));
        assert_eq!(BackendKind::Candle.to_string(), "candle");
        assert!("torch".parse::<BackendKind>().unwrap_err().contains("native or candle"));
        if !cfg!(feature = "cuda") {
            let e = DeviceSpec::Cuda(0).open().unwrap_err().to_string();
            assert!(e.contains("--features learner/cuda"), "{e}");
        }
    }
}
