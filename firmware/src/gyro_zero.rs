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
    /// Restarted more than the allowed number of times: the gyro is too noisy (or the robot
    /// never held still) for the motion limit. Stays so until [`GyroZeroing::restart`].
    Failed,
}

/// Averages gyro samples taken at rest; restarts when they spread more than a motion limit.
#[derive(Debug, Clone)]
pub struct GyroZeroing {
    samples: u16,
    max_spread: i16,
    max_restarts: u16,
    restarts: u16,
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
    /// Default restart budget: 50 (an assumption: a robot put down and let go settles within a
    /// few restarts; 50 tells a chip too noisy for the motion limit from one being handled).
    pub const DEFAULT_MAX_RESTARTS: u16 = 50;

    /// Zeroing over `samples` samples (at least 1), restarting if any axis spreads by more than
    /// `max_spread` raw counts, failing after `max_restarts` restarts.
    pub fn new(samples: u16, max_spread: i16, max_restarts: u16) -> Self {
        Self {
            samples: samples.max(1),
            max_spread: max_spread.max(0),
            max_restarts,
            restarts: 0,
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

    /// Restarts so far in this zeroing.
    pub fn restarts(&self) -> u16 {
        self.restarts
    }

    /// Starts over with no samples and the whole restart budget.
    pub fn restart(&mut self) {
        *self = Self::new(self.samples, self.max_spread, self.max_restarts);
    }

    /// Forgets the samples of the current average only (after motion).
    fn start_average(&mut self) {
        let restarts = self.restarts;
        self.restart();
        self.restarts = restarts;
    }

    /// Adds one raw gyro sample; after the last one, returns the mean and starts over.
    pub fn push(&mut self, gyro: [i16; 3]) -> ZeroingStatus {
        if self.restarts > self.max_restarts {
            return ZeroingStatus::Failed;
        }
        for (i, &g) in gyro.iter().enumerate() {
            self.min[i] = self.min[i].min(g);
            self.max[i] = self.max[i].max(g);
            // i32 holds 65535 samples of ±32768: `samples` is a u16, so the sum cannot overflow.
            self.sum[i] += i32::from(g);
        }
        let moved = (0..3)
            .any(|i| i32::from(self.max[i]) - i32::from(self.min[i]) > i32::from(self.max_spread));
        if moved {
            self.start_average();
            self.restarts = self.restarts.saturating_add(1);
            if self.restarts > self.max_restarts {
                return ZeroingStatus::Failed;
            }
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
        Self::new(
            Self::DEFAULT_SAMPLES,
            Self::DEFAULT_MAX_SPREAD,
            Self::DEFAULT_MAX_RESTARTS,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroing_removes_a_constant_bias() {
        let mut z = GyroZeroing::new(100, 1000, 3);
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
        let mut z = GyroZeroing::new(10, 100, 3);
        for _ in 0..5 {
            assert_eq!(z.push([0, 0, 0]), ZeroingStatus::InProgress);
        }
        assert_eq!(z.push([500, 0, 0]), ZeroingStatus::Restarted);
        assert_eq!(z.count(), 0);
    }

    #[test]
    fn zeroing_gives_up_after_its_restart_budget_and_says_so() {
        let mut z = GyroZeroing::new(10, 100, 2);
        let mut statuses = [ZeroingStatus::InProgress; 4];
        for s in &mut statuses {
            z.push([0, 0, 0]);
            *s = z.push([500, 0, 0]);
        }
        assert_eq!(
            statuses,
            [
                ZeroingStatus::Restarted,
                ZeroingStatus::Restarted,
                ZeroingStatus::Failed,
                ZeroingStatus::Failed
            ]
        );
        assert_eq!(z.push([0, 0, 0]), ZeroingStatus::Failed);
        z.restart();
        assert_eq!(z.push([0, 0, 0]), ZeroingStatus::InProgress);
    }
}
