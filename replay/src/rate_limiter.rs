//! Keeps sampling and inserting in a fixed ratio (Reverb's `SampleToInsertRatio`).
//!
//! With `spi` sampled transitions per inserted transition, `diff = inserts * spi - samples`
//! must stay within `offset +- error_buffer`, where `offset = spi * min_size`. A sample of B
//! items waits while `diff - B < offset - error_buffer` (the learner is ahead); an insert waits
//! while `diff + spi > offset + error_buffer` (the actors are ahead). Below `min_size` inserts
//! never wait and samples always do. A ratio of 0 turns the limiter off.

/// Why a rate limiter cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RateLimiterError {
    /// The buffer is too small for one step of either side: it would deadlock.
    #[error(
        "samples_per_insert_error_buffer {buffer} must be at least the larger of \
         samples_per_insert ({spi}) and the batch size ({batch}), or the limiter deadlocks"
    )]
    BufferTooSmall {
        /// The error buffer.
        buffer: f64,
        /// samples per insert.
        spi: f64,
        /// Largest batch.
        batch: usize,
    },
}

/// The counters and rule of the limiter; the counters are part of the snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct RateLimiter {
    samples_per_insert: f64,
    min_size: u64,
    error_buffer: f64,
    /// Transitions inserted.
    pub inserts: u64,
    /// Transitions sampled.
    pub samples: u64,
}

impl RateLimiter {
    /// A limiter; `max_batch` is the largest batch a sample may ask for.
    pub fn new(
        samples_per_insert: f64,
        min_size: u64,
        error_buffer: f64,
        max_batch: usize,
    ) -> Result<Self, RateLimiterError> {
        if samples_per_insert > 0.0 && error_buffer < samples_per_insert.max(max_batch as f64) {
            return Err(RateLimiterError::BufferTooSmall {
                buffer: error_buffer,
                spi: samples_per_insert,
                batch: max_batch,
            });
        }
        Ok(Self {
            samples_per_insert,
            min_size,
            error_buffer,
            inserts: 0,
            samples: 0,
        })
    }

    fn diff(&self) -> f64 {
        self.inserts as f64 * self.samples_per_insert - self.samples as f64
    }

    fn offset(&self) -> f64 {
        self.samples_per_insert * self.min_size as f64
    }

    /// True when the limiter is off.
    pub fn is_off(&self) -> bool {
        self.samples_per_insert <= 0.0
    }

    /// May one more transition be inserted now?
    pub fn can_insert(&self) -> bool {
        self.is_off()
            || self.inserts < self.min_size
            || self.diff() + self.samples_per_insert <= self.offset() + self.error_buffer
    }

    /// May `batch` transitions be sampled now (given `size` items in the table)?
    pub fn can_sample(&self, size: u64, batch: usize) -> bool {
        if size < self.min_size.max(1) {
            return false;
        }
        self.is_off() || self.diff() - batch as f64 >= self.offset() - self.error_buffer
    }

    /// Counts an insert.
    pub fn on_insert(&mut self) {
        self.inserts += 1;
    }

    /// Counts a sampled batch.
    pub fn on_sample(&mut self, batch: usize) {
        self.samples += batch as u64;
    }

    /// Sampled per inserted so far.
    pub fn ratio(&self) -> f64 {
        if self.inserts == 0 {
            0.0
        } else {
            self.samples as f64 / self.inserts as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs an inserter that tries `ins` inserts per tick and a sampler that tries `smp`
    /// batches per tick, and returns the limiter after `ticks`.
    fn simulate(ins: u32, smp: u32, ticks: u32) -> (RateLimiter, f64) {
        let batch = 32;
        let mut rl = RateLimiter::new(8.0, 100, 640.0, batch).expect("valid");
        let mut worst: f64 = 0.0;
        for _ in 0..ticks {
            for _ in 0..ins {
                if rl.can_insert() {
                    rl.on_insert();
                }
            }
            for _ in 0..smp {
                if rl.can_sample(rl.inserts, batch) {
                    rl.on_sample(batch);
                }
            }
            if rl.inserts > 1000 {
                worst = worst.max((rl.diff() - rl.offset()).abs());
            }
        }
        (rl, worst)
    }

    #[test]
    fn holds_the_ratio_with_a_fast_sampler() {
        let (rl, worst) = simulate(1, 100, 20_000);
        assert!(rl.inserts > 10_000, "inserts never wait on a fast sampler");
        assert!((rl.ratio() - 8.0).abs() < 0.5, "ratio {}", rl.ratio());
        assert!(worst <= 640.0 + 32.0, "drift {worst}");
    }

    #[test]
    fn holds_the_ratio_with_a_fast_inserter() {
        let (rl, worst) = simulate(100, 1, 20_000);
        assert!(rl.samples > 100_000, "the sampler keeps going");
        assert!((rl.ratio() - 8.0).abs() < 0.5, "ratio {}", rl.ratio());
        assert!(worst <= 640.0 + 8.0, "drift {worst}");
    }

    #[test]
    fn never_deadlocks_one_side_always_may_go() {
        let batch = 256;
        let mut rl = RateLimiter::new(3.0, 10, 256.0, batch).expect("valid");
        let mut rng = crate::sampler::Rng::new(1);
        for _ in 0..100_000 {
            let ci = rl.can_insert();
            let cs = rl.can_sample(rl.inserts, batch);
            assert!(
                ci || cs,
                "deadlock at inserts {} samples {}",
                rl.inserts,
                rl.samples
            );
            if ci && (rng.next_u64() & 1 == 0 || !cs) {
                rl.on_insert();
            } else {
                rl.on_sample(batch);
            }
        }
    }

    #[test]
    fn a_buffer_smaller_than_a_batch_is_refused() {
        assert!(RateLimiter::new(1.0, 10, 100.0, 256).is_err());
        assert!(
            RateLimiter::new(0.0, 10, 0.0, 256).is_ok(),
            "off needs no buffer"
        );
    }
}
