//! A samples-per-insert rate limiter in the spirit of Reverb's `SampleToInsertRatio`: the replay
//! ratio is a setting, and the two sides can never both be blocked.
//!
//! With `diff = inserts * spi - samples` (counted in sampled items, not batches), `offset =
//! spi * min_size` and error buffer `E`: inserting `n` items is allowed while
//! `diff + n * spi <= offset + E`; sampling `n` items is allowed once `inserts >= min_size` and while
//! `diff - n >= offset - E`. Validation demands `E >= max(1, spi) + largest batch`, which guarantees
//! that whenever one side is blocked the other can proceed (property-tested below).

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RateLimitConfig {
    /// Sampled items per inserted item (the replay ratio). `0` disables the ratio: only `min_size` holds.
    pub samples_per_insert: f64,
    /// Items that must have been inserted before the first sample.
    pub min_size: u64,
    /// Allowed deviation, in sampled items, from the exact ratio.
    pub error_buffer: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid rate limit: {0}")]
pub struct RateLimitError(String);

#[derive(Clone, Debug)]
pub struct RateLimiter {
    cfg: RateLimitConfig,
    inserts: u64,
    samples: u64,
}

impl RateLimitConfig {
    /// Validate for batches of up to `max_batch` items.
    pub fn validate(&self, max_batch: usize) -> Result<(), RateLimitError> {
        let spi = self.samples_per_insert;
        if !(spi.is_finite() && spi >= 0.0) {
            return Err(RateLimitError(format!("samples_per_insert must be >= 0, got {spi}")));
        }
        if spi > 0.0 && (self.error_buffer.is_nan() || self.error_buffer < spi.max(1.0) + max_batch as f64) {
            return Err(RateLimitError(format!(
                "error_buffer {} must be at least max(1, samples_per_insert) + the largest batch ({}) or the two sides can deadlock",
                self.error_buffer,
                spi.max(1.0) + max_batch as f64
            )));
        }
        Ok(())
    }
}

impl RateLimiter {
    pub fn new(cfg: RateLimitConfig, max_batch: usize) -> Result<RateLimiter, RateLimitError> {
        cfg.validate(max_batch)?;
        Ok(RateLimiter {
            cfg,
            inserts: 0,
            samples: 0,
        })
    }

    /// Resume with counters restored from a snapshot.
    pub fn with_counts(mut self, inserts: u64, samples: u64) -> RateLimiter {
        self.inserts = inserts;
        self.samples = samples;
        self
    }

    fn diff(&self) -> f64 {
        self.inserts as f64 * self.cfg.samples_per_insert - self.samples as f64
    }

    fn offset(&self) -> f64 {
        self.cfg.samples_per_insert * self.cfg.min_size as f64
    }

    pub fn can_insert(&self, n: u64) -> bool {
        if self.cfg.samples_per_insert == 0.0 || self.inserts < self.cfg.min_size {
            return true;
        }
        self.diff() + n as f64 * self.cfg.samples_per_insert <= self.offset() + self.cfg.error_buffer
    }

    pub fn can_sample(&self, n: u64) -> bool {
        if self.inserts < self.cfg.min_size.max(1) {
            return false;
        }
        if self.cfg.samples_per_insert == 0.0 {
            return true;
        }
        self.diff() - n as f64 >= self.offset() - self.cfg.error_buffer
    }

    pub fn inserted(&mut self, n: u64) {
        self.inserts += n;
    }

    pub fn sampled(&mut self, n: u64) {
        self.samples += n;
    }

    pub fn counts(&self) -> (u64, u64) {
        (self.inserts, self.samples)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn ratio_is_enforced() {
        let cfg = RateLimitConfig {
            samples_per_insert: 4.0,
            min_size: 10,
            error_buffer: 100.0,
        };
        let mut r = RateLimiter::new(cfg, 64).unwrap();
        assert!(!r.can_sample(1), "below min size");
        r.inserted(10);
        assert!(r.can_sample(64));
        // Sample far ahead of the ratio: eventually refused until more inserts arrive.
        let mut taken = 0;
        while r.can_sample(8) {
            r.sampled(8);
            taken += 8;
        }
        // diff - n >= offset - E with diff = 10 * 4 - taken and offset = 4 * 10: the last batch of
        // 8 allowed starts at taken = 88, so exactly 96 are taken.
        assert_eq!(taken, 96);
        assert!(r.can_insert(1));
        assert!(RateLimiter::new(
            RateLimitConfig {
                error_buffer: 2.0,
                ..cfg
            },
            64
        )
        .is_err());
    }

    proptest! {
        // Whatever the sequence of attempts, one side can always proceed.
        #[test]
        fn never_deadlocks(spi in 0.1..16.0f64, min in 0u64..50, extra in 0.0..100.0f64, batch in 1u64..64,
                           ops in prop::collection::vec(any::<bool>(), 1..400)) {
            let cfg = RateLimitConfig { samples_per_insert: spi, min_size: min, error_buffer: spi.max(1.0) + batch as f64 + extra };
            let mut r = RateLimiter::new(cfg, batch as usize).unwrap();
            for want_insert in ops {
                let (ci, cs) = (r.can_insert(1), r.can_sample(batch));
                prop_assert!(ci || cs, "deadlock at {:?}", r.counts());
                if (want_insert && ci) || !cs { r.inserted(1); } else { r.sampled(batch); }
            }
        }
    }
}
