//! Start-up gyro zeroing: average N samples at rest and subtract the mean afterwards.
//!
//! The Table 2 offset registers cancel the chip's factory bias only up to a residual of tenths of
//! a degree per second, and that residual drifts with temperature; integrated by the filter it
//! would tilt the estimate, so every balancing firmware re-zeroes the gyro at power-up.

/// Progress of [`GyroZeroing`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ZeroingStatus {
    /// More samples are needed.
    InProgress,
    /// The robot moved (spread beyond the limit): the average restarted from zero samples.
    Restarted,
    /// Done: the mean gyro reading in raw counts, X, Y, Z, to subtract from later samples.
    Done([f32; 3]),
}

/// Averages gyro samples taken at rest; restarts when they spread more than a motion limit.
#[derive(Debug, Clone)]
pub struct GyroZeroing {
    samples: u16,
    max_spread: i16,
    count: u16,
    sum: [i32; 3],
    min: [i16; 3],
    max: [i16; 3],
}

impl GyroZeroing {
    /// Default number of samples: 1 s at the 200 Hz control rate (an assumption; the paper is silent).
    pub const DEFAULT_SAMPLES: u16 = 200;
    /// Default motion limit: 1000 raw counts (≈ 7.6 °/s at ±250 °/s), far above sensor noise.
    pub const DEFAULT_MAX_SPREAD: i16 = 1000;

    /// Zeroing over `samples` samples (at least 1), restarting if any axis spreads by more than
    /// `max_spread` raw counts.
    pub fn new(samples: u16, max_spread: i16) -> Self {
        Self {
            samples: samples.max(1),
            max_spread: max_spread.max(0),
            count: 0,
            sum: [0; 3],
            min: [i16::MAX; 3],
            max: [i16::MIN; 3],
        }
    }

    /// Samples taken so far towards the current average.
    pub fn count(&self) -> u16 {
        self.count
    }

    /// Starts over with no samples.
    pub fn restart(&mut self) {
        *self = Self::new(self.samples, self.max_spread);
    }

    /// Adds one raw gyro sample; after the last one, returns the mean and starts over.
    pub fn push(&mut self, gyro: [i16; 3]) -> ZeroingStatus {
        for (i, &g) in gyro.iter().enumerate() {
            self.min[i] = self.min[i].min(g);
            self.max[i] = self.max[i].max(g);
            // i32 holds 65535 samples of ±32768: `samples` is a u16, so the sum cannot overflow.
            self.sum[i] += i32::from(g);
        }
        let moved = (0..3)
            .any(|i| i32::from(self.max[i]) - i32::from(self.min[i]) > i32::from(self.max_spread));
        if moved {
            self.restart();
            return ZeroingStatus::Restarted;
        }
        self.count += 1;
        if self.count < self.samples {
            return ZeroingStatus::InProgress;
        }
        let n = f32::from(self.count);
        let mean = self.sum.map(|s| s as f32 / n);
        self.restart();
        ZeroingStatus::Done(mean)
    }
}

impl Default for GyroZeroing {
    fn default() -> Self {
        Self::new(Self::DEFAULT_SAMPLES, Self::DEFAULT_MAX_SPREAD)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroing_removes_a_constant_bias() {
        let mut z = GyroZeroing::new(100, 1000);
        let mut out = None;
        for k in 0..100i16 {
            // Constant bias (37, -12, 5) plus a small zero-mean alternating noise.
            let n = if k % 2 == 0 { 3 } else { -3 };
            if let ZeroingStatus::Done(b) = z.push([37 + n, -12 - n, 5]) {
                out = Some(b);
            }
        }
        let b = out.expect("zeroing finishes after 100 samples");
        assert_eq!(b, [37.0, -12.0, 5.0]);
        let zeroed: [f32; 3] = core::array::from_fn(|i| [40.0, -15.0, 5.0][i] - b[i]);
        assert_eq!(zeroed, [3.0, -3.0, 0.0]);
    }

    #[test]
    fn motion_during_zeroing_restarts_it() {
        let mut z = GyroZeroing::new(10, 100);
        for _ in 0..5 {
            assert_eq!(z.push([0, 0, 0]), ZeroingStatus::InProgress);
        }
        assert_eq!(z.push([500, 0, 0]), ZeroingStatus::Restarted);
        assert_eq!(z.count(), 0);
    }
}
