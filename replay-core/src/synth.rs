//! Deterministic synthetic transitions for load generation and end-to-end tests: every field is a
//! function of (actor, seq), so a test can check that what arrives is exactly what was sent.

use crate::record::Transition;

pub fn transition(actor: u32, seq: u64, obs_dim: usize) -> Transition {
    let s: Vec<f32> = (0..obs_dim)
        .map(|i| ((seq as f32) * 0.001 + i as f32 * 0.01) % 1.0)
        .collect();
    let mut t = Transition::from_parts(&s, &s);
    t.action = (seq % 8) as u8;
    t.next_baseline_action = ((seq + 1) % 8) as u8;
    t.mask = (seq as u16) & 0x3ff;
    t.reward = seq.is_multiple_of(7) as u8 as f32;
    t.done = seq.is_multiple_of(7) as u8;
    t.episode_id = seq / 100;
    t.step = (seq % 100) as u32;
    t.actor_id = actor;
    t.seq = seq;
    t
}
