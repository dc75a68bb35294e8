//! TensorBoard event files: TFRecord framing (length, masked CRC-32C of the length, the `Event`
//! message, masked CRC-32C of the message) over the `Event` proto, a buffered writer of scalar
//! events and a reader that checks every CRC and tells a truncated trailing record from a corrupt
//! one. Hand-written because `tensorboard-rs` is unmaintained (its repository points elsewhere)
//! and `syntaxdot-summary` has no reader; the format is public and this is all of it we use.
//!
//! **Invariant**: a file this writer leaves is a prefix of whole records (each `write` appends
//! whole records; `flush` pushes them to the OS), so a reader of a live file sees at most one
//! partial trailing record, reported as [`TruncatedTail`](TfEventsError::TruncatedTail).

use pb::{event, summary, Event, Summary};
use prost::Message;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TfEventsError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: record at byte {offset}: {reason}")]
    Corrupt { path: String, offset: u64, reason: String },
    #[error("{path}: the last record (at byte {offset}) is cut short: {have} of {need} bytes")]
    TruncatedTail {
        path: String,
        offset: u64,
        have: u64,
        need: u64,
    },
}

/// TFRecord's masked CRC-32C (Castagnoli): rotated right by 15 and offset, so a CRC of data that
/// itself holds CRCs stays well distributed.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One framed record: 8-byte little-endian length, its masked CRC, the data, the data's masked CRC.
pub fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// Split framed bytes into records' data, checking both CRCs of each. `path` names the source in errors.
pub fn unframe(bytes: &[u8], path: &str) -> Result<Vec<Vec<u8>>, TfEventsError> {
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < bytes.len() {
        let rest = &bytes[at..];
        let truncated = |need: u64| TfEventsError::TruncatedTail {
            path: path.into(),
            offset: at as u64,
            have: rest.len() as u64,
            need,
        };
        let corrupt = |reason: String| TfEventsError::Corrupt {
            path: path.into(),
            offset: at as u64,
            reason,
        };
        if rest.len() < 12 {
            return Err(truncated(12));
        }
        let (len_bytes, len_crc) = (&rest[..8], u32::from_le_bytes(rest[8..12].try_into().unwrap()));
        if masked_crc(len_bytes) != len_crc {
            return Err(corrupt("the length's CRC does not match".into()));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap());
        let need = len
            .checked_add(16)
            .ok_or_else(|| corrupt(format!("impossible length {len}")))?;
        if (rest.len() as u64) < need {
            return Err(truncated(need));
        }
        let data = &rest[12..12 + len as usize];
        let crc = u32::from_le_bytes(rest[12 + len as usize..need as usize].try_into().unwrap());
        if masked_crc(data) != crc {
            return Err(corrupt("the data's CRC does not match".into()));
        }
        out.push(data.to_vec());
        at += need as usize;
    }
    Ok(out)
}

/// One scalar point as read back.
#[derive(Clone, Debug, PartialEq)]
pub struct Scalar {
    pub tag: String,
    pub step: i64,
    pub wall_time: f64,
    pub value: f32,
}

/// Every scalar in an event file, in file order (the version record skipped).
pub fn read_scalars(path: &Path) -> Result<Vec<Scalar>, TfEventsError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| TfEventsError::Io {
        path: p.clone(),
        source,
    })?;
    let mut out = Vec::new();
    for (i, rec) in unframe(&bytes, &p)?.into_iter().enumerate() {
        let e = Event::decode(rec.as_slice()).map_err(|e| TfEventsError::Corrupt {
            path: p.clone(),
            offset: i as u64,
            reason: format!("record {i} is not an Event ({e})"),
        })?;
        if let Some(event::What::Summary(s)) = e.what {
            for v in s.value {
                if let Some(summary::value::Value::SimpleValue(x)) = v.value {
                    out.push(Scalar {
                        tag: v.tag,
                        step: e.step,
                        wall_time: e.wall_time,
                        value: x,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// The event files in `dir` (names holding `tfevents`), sorted by name.
pub fn event_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.contains("tfevents"))
        })
        .collect();
    v.sort();
    v
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Appends scalar events to `dir/events.out.tfevents.<seconds>.<name>` (TensorBoard reads every
/// such file in a folder as one run). Buffered: call [`flush`](Self::flush) to make points visible.
pub struct EventWriter {
    file: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Create `dir` if needed and a new event file in it, starting with the version record.
    pub fn create(dir: &Path, name: &str) -> Result<EventWriter, TfEventsError> {
        let io = |source, p: &Path| TfEventsError::Io {
            path: p.display().to_string(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(|e| io(e, dir))?;
        let t = now();
        let path = dir.join(format!("events.out.tfevents.{}.{name}", t as u64));
        let file = File::create(&path).map_err(|e| io(e, &path))?;
        let mut w = EventWriter {
            file: BufWriter::new(file),
            path,
        };
        w.event(&Event {
            wall_time: t,
            step: 0,
            what: Some(event::What::FileVersion("brain.Event:2".into())),
        })?;
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn event(&mut self, e: &Event) -> Result<(), TfEventsError> {
        let rec = frame(&e.encode_to_vec());
        self.file.write_all(&rec).map_err(|source| TfEventsError::Io {
            path: self.path.display().to_string(),
            source,
        })
    }

    /// Scalars at one step, as one event (non-finite values are skipped: TensorBoard cannot plot them).
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> Result<(), TfEventsError> {
        let value = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|&(tag, v)| summary::Value {
                tag: tag.to_string(),
                value: Some(summary::value::Value::SimpleValue(v as f32)),
            })
            .collect();
        self.event(&Event {
            wall_time: now(),
            step: step.min(i64::MAX as u64) as i64,
            what: Some(event::What::Summary(Summary { value })),
        })
    }

    pub fn flush(&mut self) -> Result<(), TfEventsError> {
        self.file.flush().map_err(|source| TfEventsError::Io {
            path: self.path.display().to_string(),
            source,
        })
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.file.flush();
    }
}

/// The part of TensorFlow's `Event` and `Summary` (tensorflow/core/util/event.proto and
/// tensorflow/core/framework/summary.proto) that scalar curves use, with their field numbers, so
/// TensorBoard and any TFRecord reader read these files. Declared with prost's derive rather than
/// generated: three messages do not need a build script.
pub mod pb {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        /// Seconds since the Unix epoch.
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(oneof = "event::What", tags = "3, 5")]
        pub what: Option<event::What>,
    }

    pub mod event {
        #[derive(Clone, PartialEq, prost::Oneof)]
        pub enum What {
            /// "brain.Event:2" in a file's first event.
            #[prost(string, tag = "3")]
            FileVersion(String),
            #[prost(message, tag = "5")]
            Summary(super::Summary),
        }
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<summary::Value>,
    }

    pub mod summary {
        #[derive(Clone, PartialEq, prost::Message)]
        pub struct Value {
            #[prost(string, tag = "1")]
            pub tag: String,
            #[prost(oneof = "value::Value", tags = "2")]
            pub value: Option<value::Value>,
        }

        pub mod value {
            #[derive(Clone, PartialEq, prost::Oneof)]
            pub enum Value {
                #[prost(float, tag = "2")]
                SimpleValue(f32),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_and_the_mask_match_known_vectors() {
        // CRC-32C check value (RFC 3720 / the Castagnoli paper) and its TFRecord mask.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
        // 32 zero bytes: the iSCSI test vector.
        assert_eq!(crc32c::crc32c(&[0u8; 32]), 0x8a91_36aa);
        // The framed length of an empty record, as TensorFlow's record writer frames it.
        let f = frame(b"");
        assert_eq!(&f[..8], &[0u8; 8]);
        assert_eq!(u32::from_le_bytes(f[8..12].try_into().unwrap()), masked_crc(&[0u8; 8]));
    }

    fn tmp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("ubrl-tfevents-{}-{name}", std::process::id()))
    }

    #[test]
    fn scalars_round_trip_through_the_reader() {
        let dir = tmp("rt");
        let mut w = EventWriter::create(&dir, "test").unwrap();
        w.scalars(10, &[("a/x", 1.5), ("a/y", -2.0)]).unwrap();
        w.scalars(20, &[("a/x", 3.0), ("nan", f64::NAN)]).unwrap();
        w.flush().unwrap();
        let got = read_scalars(w.path()).unwrap();
        let pts: Vec<(&str, i64, f32)> = got.iter().map(|s| (s.tag.as_str(), s.step, s.value)).collect();
        assert_eq!(pts, vec![("a/x", 10, 1.5), ("a/y", 10, -2.0), ("a/x", 20, 3.0)]);
        assert!(got.iter().all(|s| s.wall_time > 1.6e9));
        assert_eq!(event_files(&dir), vec![w.path().to_path_buf()]);
        drop(w);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_cut_tail_and_flipped_bytes_are_told_apart() {
        let mut bytes = frame(b"first");
        bytes.extend(frame(b"second record"));
        assert_eq!(unframe(&bytes, "m").unwrap().len(), 2);
        for cut in 1..frame(b"second record").len() {
            let e = unframe(&bytes[..bytes.len() - cut], "m").unwrap_err();
            assert!(
                matches!(e, TfEventsError::TruncatedTail { offset: 21, .. }),
                "cut {cut}: {e}"
            );
        }
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x10;
            // A flipped length byte may also read as a (longer) cut tail; never as a good file.
            assert!(unframe(&b, "m").is_err(), "flip at {i} went unnoticed");
        }
    }
}
