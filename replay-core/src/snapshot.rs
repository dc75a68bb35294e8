//! The replay snapshot file: the buffer plus every actor's sequence accounting, so a restored
//! service knows what each actor had delivered and counts a real gap as loss (and a resent record
//! as a duplicate) instead of guessing. Pure: bytes in, bytes out.

use crate::buffer::{BufferError, PrioritizedBuffer};
use std::collections::BTreeMap;

/// What the service knew when it wrote the snapshot, beside the buffer.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Accounting {
    /// Per actor: the incarnation last seen and the next sequence number expected from it.
    pub actors: BTreeMap<u32, (u32, u64)>,
    /// The service's cumulative counters by name (received, lost, duplicates, rejected, ...), so
    /// they go on from where the snapshot left them, as the buffer's own counters do.
    pub counters: BTreeMap<String, u64>,
}

const MAGIC: &[u8; 8] = b"UBRLSNP\0";
const VERSION: u32 = 1;
/// magic, version, actor count, counter count.
const HEADER: usize = 8 + 4 + 4 + 4;
/// actor id, incarnation, next sequence number.
const ACTOR: usize = 4 + 4 + 8;
/// The buffer's own format starts with this (snapshots written before the accounting existed).
const BUFFER_MAGIC: &[u8; 8] = b"UBRLRPL\0";

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("{0}")]
    Format(String),
    #[error(transparent)]
    Buffer(#[from] BufferError),
}

/// Layout: magic, version, actor count n, counter count m, n × (actor id, incarnation, next seq),
/// m × (name length u8, name, value u64), the buffer's own checksummed encoding, then CRC-32 of
/// everything before it. All little-endian.
pub fn encode(buffer: &PrioritizedBuffer, acc: &Accounting) -> Vec<u8> {
    let body = buffer.encode();
    let mut b = Vec::with_capacity(HEADER + acc.actors.len() * ACTOR + 64 * acc.counters.len() + body.len() + 4);
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(&VERSION.to_le_bytes());
    b.extend_from_slice(&(acc.actors.len() as u32).to_le_bytes());
    b.extend_from_slice(&(acc.counters.len() as u32).to_le_bytes());
    for (&actor, &(incarnation, next_seq)) in &acc.actors {
        b.extend_from_slice(&actor.to_le_bytes());
        b.extend_from_slice(&incarnation.to_le_bytes());
        b.extend_from_slice(&next_seq.to_le_bytes());
    }
    for (name, v) in &acc.counters {
        assert!(name.len() <= 255, "counter name {name:?} is too long");
        b.push(name.len() as u8);
        b.extend_from_slice(name.as_bytes());
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.extend_from_slice(&body);
    let crc = crc32fast::hash(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    b
}

/// Decode [`encode`]'s output; a buffer-only snapshot (the older format) gives no accounting.
/// Truncated, corrupt or foreign bytes are refused whole.
pub fn decode(bytes: &[u8]) -> Result<(PrioritizedBuffer, Option<Accounting>), SnapshotError> {
    let bad = |m: String| SnapshotError::Format(m);
    if bytes.starts_with(BUFFER_MAGIC) {
        return Ok((PrioritizedBuffer::decode(bytes)?, None));
    }
    if bytes.len() < HEADER + 4 {
        return Err(bad(format!(
            "{} bytes is shorter than the snapshot header",
            bytes.len()
        )));
    }
    if &bytes[..8] != MAGIC {
        return Err(bad("not a replay snapshot (bad magic)".into()));
    }
    let (body, tail) = bytes.split_at(bytes.len() - 4);
    if crc32fast::hash(body) != u32::from_le_bytes(tail.try_into().unwrap()) {
        return Err(bad("checksum mismatch (truncated or corrupt)".into()));
    }
    let u32_at = |o: usize| u32::from_le_bytes(body[o..o + 4].try_into().unwrap());
    if u32_at(8) != VERSION {
        return Err(bad(format!("unsupported snapshot version {}", u32_at(8))));
    }
    let (n, m) = (u32_at(12) as usize, u32_at(16) as usize);
    let mut end = HEADER + n.saturating_mul(ACTOR);
    if end > body.len() {
        return Err(bad(format!("{n} actors do not fit in {} bytes", body.len())));
    }
    let mut acc = Accounting::default();
    for i in 0..n {
        let o = HEADER + i * ACTOR;
        let next = u64::from_le_bytes(body[o + 8..o + 16].try_into().unwrap());
        if acc.actors.insert(u32_at(o), (u32_at(o + 4), next)).is_some() {
            return Err(bad(format!("actor {} appears twice", u32_at(o))));
        }
    }
    for _ in 0..m {
        let len = *body.get(end).ok_or_else(|| bad("counters run past the end".into()))? as usize;
        let (name, value) = (end + 1..end + 1 + len, end + 1 + len..end + 9 + len);
        if value.end > body.len() {
            return Err(bad("counters run past the end".into()));
        }
        let name = std::str::from_utf8(&body[name]).map_err(|_| bad("a counter name is not utf-8".into()))?;
        let v = u64::from_le_bytes(body[value.clone()].try_into().unwrap());
        if acc.counters.insert(name.to_string(), v).is_some() {
            return Err(bad(format!("counter {name:?} appears twice")));
        }
        end = value.end;
    }
    Ok((PrioritizedBuffer::decode(&body[end..])?, Some(acc)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::buffer::BufferConfig;
    use crate::record::Transition;

    fn buffer(n: usize) -> PrioritizedBuffer {
        let mut b = PrioritizedBuffer::new(BufferConfig {
            capacity: 64,
            alpha: 0.6,
            eps: 1e-3,
        })
        .unwrap();
        let ts: Vec<Transition> = (0..n)
            .map(|i| Transition {
                reward: i as f32,
                ..Default::default()
            })
            .collect();
        b.insert_batch(&ts);
        b
    }

    #[test]
    fn round_trips_buffer_and_accounting() {
        let acc = Accounting {
            actors: [(0, (7, 120)), (3, (9, u64::MAX - 1))].into_iter().collect(),
            counters: [("lost".to_string(), 5), ("rejected.nan".to_string(), 1 << 40)]
                .into_iter()
                .collect(),
        };
        let bytes = encode(&buffer(10), &acc);
        let (b, a) = decode(&bytes).unwrap();
        assert_eq!(a, Some(acc));
        assert_eq!(b.encode(), buffer(10).encode());
    }

    #[test]
    fn a_buffer_only_snapshot_has_no_accounting() {
        let (b, a) = decode(&buffer(3).encode()).unwrap();
        assert_eq!((b.len(), a), (3, None));
    }

    #[test]
    fn every_truncation_and_a_flipped_byte_are_refused() {
        let acc = Accounting {
            actors: [(1, (2, 3))].into_iter().collect(),
            counters: [("duplicates".to_string(), 2)].into_iter().collect(),
        };
        let bytes = encode(&buffer(2), &acc);
        for cut in 0..bytes.len() {
            assert!(decode(&bytes[..cut]).is_err(), "truncated at {cut}");
        }
        for at in [0, 9, 13, 20, bytes.len() / 2, bytes.len() - 1] {
            let mut b = bytes.clone();
            b[at] ^= 0x40;
            assert!(decode(&b).is_err(), "flipped byte {at}");
        }
    }
}
