//! The transition record: the one wire format between actors, the replay service and the learner.
//!
//! Layout (`#[repr(C)]`, 312 bytes, little-endian on every supported target, no padding):
//!
//! | offset | field | type | meaning |
//! |---|---|---|---|
//! | 0 | `state` | `[f32; 32]` | observation s_t; only the first `obs_dim` entries are meaningful, the rest are 0 |
//! | 128 | `next_state` | `[f32; 32]` | observation s_{t+1} (same rule) |
//! | 256 | `reward` | `f32` | r_t |
//! | 260 | `init_priority` | `f32` | the actor's initial priority; `0` means "use the running maximum" |
//! | 264 | `episode_id` | `u64` | actor-local episode counter |
//! | 272 | `policy_version` | `u64` | weights version the actor acted with |
//! | 280 | `seq` | `u64` | per-actor sequence number, consecutive from 0 (loss detection) |
//! | 288 | `actor_id` | `u32` | |
//! | 292 | `step` | `u32` | decision index inside the episode |
//! | 296 | `incarnation` | `u32` | random per publisher start: tells a restarted actor from a late packet |
//! | 300 | `obs_dim` | `u16` | observation length, at most [`OBS_MAX`] |
//! | 302 | `mask` | `u16` | bootstrap mask, bit k = head k trains on this transition |
//! | 304 | `action` | `u8` | a_t |
//! | 305 | `next_baseline_action` | `u8` | π_rb(s_{t+1}), the paper's TD-target action |
//! | 306 | `done` | `u8` | 1 if `next_state` is terminal, else 0 |
//! | 307 | `horizon` | `u8` | n: decisions from `state` to `next_state` (n-step returns); `reward` is then Σ γ^i r_{t+i} and the bootstrap is discounted by γ^n; 0 reads as 1 |
//! | 308 | `_reserved` | `[u8; 4]` | must be 0 (pads the record to 312 bytes) |
//!
//! With n-step returns `next_state`, `next_baseline_action` and `done` describe s_{t+n}, not s_{t+1}.
//! The iceoryx2 type name is `ubrl::Transition/v1`; changing the layout means a new name. (`horizon`
//! took a byte that was reserved and zero, which reads as a one-step record: same layout, same name.)

/// Largest observation the record carries (defined once, by the simulator's observation).
pub use sim::OBS_MAX;
/// Largest ensemble the bootstrap mask can address.
pub const HEADS_MAX: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C)]
pub struct Transition {
    pub state: [f32; OBS_MAX],
    pub next_state: [f32; OBS_MAX],
    pub reward: f32,
    pub init_priority: f32,
    pub episode_id: u64,
    pub policy_version: u64,
    pub seq: u64,
    pub actor_id: u32,
    pub step: u32,
    pub incarnation: u32,
    pub obs_dim: u16,
    pub mask: u16,
    pub action: u8,
    pub next_baseline_action: u8,
    pub done: u8,
    pub horizon: u8,
    pub _reserved: [u8; 4],
}

const _: () = assert!(std::mem::size_of::<Transition>() == 312);

impl Default for Transition {
    fn default() -> Self {
        Transition {
            state: [0.0; OBS_MAX],
            next_state: [0.0; OBS_MAX],
            reward: 0.0,
            init_priority: 0.0,
            episode_id: 0,
            policy_version: 0,
            seq: 0,
            actor_id: 0,
            step: 0,
            incarnation: 0,
            obs_dim: 0,
            mask: 0,
            action: 0,
            next_baseline_action: 0,
            done: 0,
            horizon: 1,
            _reserved: [0; 4],
        }
    }
}

/// What a valid transition must look like for one configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub obs_dim: usize,
    pub n_actions: usize,
    pub n_heads: usize,
}

/// Why a transition was refused. Every variant is counted separately by the service.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum Reject {
    #[error("observation length {got} differs from the configured {want}")]
    WrongObsDim { got: usize, want: usize },
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("action {got} out of range (0..{n})")]
    ActionOutOfRange { got: usize, n: usize },
    #[error("next baseline action {got} out of range (0..{n})")]
    BaselineActionOutOfRange { got: usize, n: usize },
    #[error("bootstrap mask {mask:#06x} sets heads beyond the {n} configured")]
    MaskOutOfRange { mask: u16, n: usize },
    #[error("done flag {0} is neither 0 nor 1")]
    BadDone(u8),
    #[error("initial priority {0} is negative")]
    NegativePriority(f32),
    #[error("reserved byte or padding entries are not zero")]
    Reserved,
    /// A sequence number no live actor can send: `u64::MAX`, or a jump of more than
    /// `sequence::MAX_SEQ_GAP` past the next expected one (it would count that many as lost).
    #[error("sequence number {got} is implausible (next expected {expected})")]
    ImplausibleSeq { got: u64, expected: u64 },
}

impl Reject {
    /// Stable, lowercase label used in counters and the `Stats` RPC.
    pub fn label(&self) -> &'static str {
        match self {
            Reject::WrongObsDim { .. } => "wrong_obs_dim",
            Reject::NonFinite(_) => "non_finite",
            Reject::ActionOutOfRange { .. } => "action_out_of_range",
            Reject::BaselineActionOutOfRange { .. } => "baseline_action_out_of_range",
            Reject::MaskOutOfRange { .. } => "mask_out_of_range",
            Reject::BadDone(_) => "bad_done",
            Reject::NegativePriority(_) => "negative_priority",
            Reject::Reserved => "reserved_not_zero",
            Reject::ImplausibleSeq { .. } => "implausible_seq",
        }
    }

    pub const LABELS: [&'static str; 9] = [
        "wrong_obs_dim",
        "non_finite",
        "action_out_of_range",
        "baseline_action_out_of_range",
        "mask_out_of_range",
        "bad_done",
        "negative_priority",
        "reserved_not_zero",
        "implausible_seq",
    ];
}

impl Transition {
    /// Build a record from slices (the actor side). Panics only on programming errors: slices longer
    /// than [`OBS_MAX`].
    pub fn from_parts(state: &[f32], next_state: &[f32]) -> Transition {
        assert!(
            state.len() <= OBS_MAX && next_state.len() == state.len(),
            "observation too long for the record"
        );
        let mut t = Transition {
            obs_dim: state.len() as u16,
            ..Default::default()
        };
        t.state[..state.len()].copy_from_slice(state);
        t.next_state[..next_state.len()].copy_from_slice(next_state);
        t
    }

    pub fn state(&self) -> &[f32] {
        &self.state[..(self.obs_dim as usize).min(OBS_MAX)]
    }

    pub fn next_state(&self) -> &[f32] {
        &self.next_state[..(self.obs_dim as usize).min(OBS_MAX)]
    }

    /// Decisions from `state` to `next_state` (at least 1: a zero byte is a one-step record).
    pub fn horizon(&self) -> u32 {
        (self.horizon as u32).max(1)
    }

    /// Check the record against `shape`; the first problem found is reported.
    pub fn validate(&self, shape: &Shape) -> Result<(), Reject> {
        let d = self.obs_dim as usize;
        if d != shape.obs_dim || d > OBS_MAX {
            return Err(Reject::WrongObsDim {
                got: d,
                want: shape.obs_dim,
            });
        }
        if self.state[..d].iter().any(|v| !v.is_finite()) {
            return Err(Reject::NonFinite("state"));
        }
        if self.next_state[..d].iter().any(|v| !v.is_finite()) {
            return Err(Reject::NonFinite("next_state"));
        }
        if !self.reward.is_finite() {
            return Err(Reject::NonFinite("reward"));
        }
        if !self.init_priority.is_finite() {
            return Err(Reject::NonFinite("init_priority"));
        }
        if self.init_priority < 0.0 {
            return Err(Reject::NegativePriority(self.init_priority));
        }
        if self.action as usize >= shape.n_actions {
            return Err(Reject::ActionOutOfRange {
                got: self.action as usize,
                n: shape.n_actions,
            });
        }
        if self.next_baseline_action as usize >= shape.n_actions {
            return Err(Reject::BaselineActionOutOfRange {
                got: self.next_baseline_action as usize,
                n: shape.n_actions,
            });
        }
        if shape.n_heads < HEADS_MAX && (self.mask >> shape.n_heads) != 0 {
            return Err(Reject::MaskOutOfRange {
                mask: self.mask,
                n: shape.n_heads,
            });
        }
        if self.done > 1 {
            return Err(Reject::BadDone(self.done));
        }
        if self._reserved != [0; 4]
            || self.state[d..]
                .iter()
                .chain(&self.next_state[d..])
                .any(|&v| v.to_bits() != 0)
        {
            return Err(Reject::Reserved);
        }
        Ok(())
    }

    /// The record's bytes (its wire form; used by snapshots).
    pub fn as_bytes(&self) -> &[u8] {
        // SAFETY: `Transition` is `repr(C)`, 312 bytes with no padding (checked at compile time), and
        // every field is plain old data.
        unsafe {
            std::slice::from_raw_parts(
                (self as *const Transition).cast::<u8>(),
                std::mem::size_of::<Transition>(),
            )
        }
    }

    /// Rebuild a record from exactly 312 bytes. Any bit pattern is a valid `Transition` (all fields
    /// are integers or floats), so this cannot produce an invalid value; `validate` judges content.
    pub fn from_bytes(b: &[u8]) -> Option<Transition> {
        if b.len() != std::mem::size_of::<Transition>() {
            return None;
        }
        let mut t = Transition::default();
        // SAFETY: same layout argument as `as_bytes`; the destination is a valid, aligned Transition.
        unsafe {
            std::ptr::copy_nonoverlapping(b.as_ptr(), (&mut t as *mut Transition).cast::<u8>(), b.len());
        }
        Some(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> Shape {
        Shape {
            obs_dim: 16,
            n_actions: 8,
            n_heads: 10,
        }
    }

    fn good() -> Transition {
        let s: Vec<f32> = (0..16).map(|i| i as f32 / 16.0).collect();
        let mut t = Transition::from_parts(&s, &s);
        t.action = 7;
        t.next_baseline_action = 3;
        t.mask = 0b11_1111_1111;
        t.done = 1;
        t.reward = 1.0;
        t
    }

    #[test]
    fn layout_is_stable() {
        let t = good();
        let base = &t as *const Transition as usize;
        assert_eq!(&t.reward as *const f32 as usize - base, 256);
        assert_eq!(&t.seq as *const u64 as usize - base, 280);
        assert_eq!(&t.incarnation as *const u32 as usize - base, 296);
        assert_eq!(&t.obs_dim as *const u16 as usize - base, 300);
        assert_eq!(&t.horizon as *const u8 as usize - base, 307);
        assert_eq!(&t._reserved as *const [u8; 4] as usize - base, 308);
        assert_eq!(Transition::from_bytes(t.as_bytes()), Some(t));
        assert_eq!(Transition::from_bytes(&t.as_bytes()[1..]), None);
    }

    #[test]
    fn validation_names_each_problem() {
        let sh = shape();
        assert_eq!(good().validate(&sh), Ok(()));
        let mut t = good();
        t.state[3] = f32::NAN;
        assert_eq!(t.validate(&sh), Err(Reject::NonFinite("state")));
        let mut t = good();
        t.reward = f32::INFINITY;
        assert_eq!(t.validate(&sh).unwrap_err().label(), "non_finite");
        let mut t = good();
        t.action = 8;
        assert_eq!(t.validate(&sh), Err(Reject::ActionOutOfRange { got: 8, n: 8 }));
        let mut t = good();
        t.next_baseline_action = 200;
        assert_eq!(t.validate(&sh).unwrap_err().label(), "baseline_action_out_of_range");
        let mut t = good();
        t.mask = 1 << 10;
        assert_eq!(t.validate(&sh).unwrap_err().label(), "mask_out_of_range");
        let mut t = good();
        t.obs_dim = 17;
        assert_eq!(t.validate(&sh).unwrap_err().label(), "wrong_obs_dim");
        let mut t = good();
        t.done = 2;
        assert_eq!(t.validate(&sh), Err(Reject::BadDone(2)));
        let mut t = good();
        t.state[20] = 1.0;
        assert_eq!(t.validate(&sh), Err(Reject::Reserved));
        let mut t = good();
        t.init_priority = -1.0;
        assert_eq!(t.validate(&sh).unwrap_err().label(), "negative_priority");
        for r in [Reject::Reserved, Reject::BadDone(3)] {
            assert!(Reject::LABELS.contains(&r.label()));
        }
    }
}
