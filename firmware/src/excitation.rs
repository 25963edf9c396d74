//! A known, seeded excitation for system identification: a pseudo-random binary sequence (PRBS)
//! added to the PID cascade's output while the cascade balances.
//!
//! A balancing controller keeps its robot near one operating point, so a log of it balancing
//! says little about the motors: the commands stay small and smooth. A PRBS of amplitude `a`
//! switches between `+a` and `−a` at random multiples of its bit time, which spreads the
//! excitation over the frequencies the robot's dynamics live at and pushes the duty across the
//! motors' dead zone. The sequence is a 15-bit maximal-length LFSR (`x¹⁵ + x¹⁴ + 1`, period
//! 32,767 bits) started from the seed, so the host can regenerate it bit for bit.

/// One bit of the sequence lasts this many decisions (20 ms at the default 100 Hz decisions:
/// flat power up to about 20 Hz, above the pitch loop's bandwidth).
pub const BIT_DECISIONS: u32 = 2;

/// The 15-bit LFSR's state for `seed`: a point of the one maximal cycle spread by a
/// multiplicative hash (a small seed is a sparse state, whose first bits are mostly zeros), never
/// the all-zero state, which would stay zero.
fn lfsr_start(seed: u32) -> u16 {
    ((seed.wrapping_mul(0x9e37_79b1) >> 17) % 0x7fff) as u16 + 1
}

/// The running excitation, or none.
#[derive(Debug, Clone, PartialEq)]
pub struct Excitation {
    amplitude: f32,
    remaining: u32,
    lfsr: u16,
    bit_countdown: u32,
    value: f32,
}

impl Default for Excitation {
    fn default() -> Self {
        Self::off()
    }
}

impl Excitation {
    /// No excitation.
    pub const fn off() -> Self {
        Self {
            amplitude: 0.0,
            remaining: 0,
            lfsr: 1,
            bit_countdown: 0,
            value: 0.0,
        }
    }

    /// A PRBS of `amplitude` (output units) for `decisions` decisions from `seed`. The caller
    /// bounds amplitude and length (the protocol's limits); a non-finite or non-positive
    /// amplitude or zero length gives no excitation.
    pub fn prbs(amplitude: f32, decisions: u32, seed: u32) -> Self {
        if !(amplitude.is_finite() && amplitude > 0.0) || decisions == 0 {
            return Self::off();
        }
        Self {
            amplitude,
            remaining: decisions,
            lfsr: lfsr_start(seed),
            bit_countdown: 0,
            value: 0.0,
        }
    }

    /// Whether it is still running.
    pub fn is_active(&self) -> bool {
        self.remaining > 0
    }

    /// Decisions left.
    pub fn remaining(&self) -> u32 {
        self.remaining
    }

    /// The value added at the last decision (0 once it ended).
    pub fn value(&self) -> f32 {
        self.value
    }

    /// The value to add at this decision; advances the sequence. 0 once it ended.
    pub fn next_value(&mut self) -> f32 {
        if self.remaining == 0 {
            self.value = 0.0;
            return 0.0;
        }
        self.remaining -= 1;
        if self.bit_countdown == 0 {
            let bit = ((self.lfsr >> 14) ^ (self.lfsr >> 13)) & 1;
            self.lfsr = ((self.lfsr << 1) | bit) & 0x7fff;
            self.bit_countdown = BIT_DECISIONS;
            self.value = if bit == 1 {
                self.amplitude
            } else {
                -self.amplitude
            };
        }
        self.bit_countdown -= 1;
        self.value
    }

    /// Ends it now.
    pub fn stop(&mut self) {
        *self = Self::off();
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn the_sequence_is_binary_seeded_bounded_and_ends() {
        let mut e = Excitation::prbs(0.2, 1000, 7);
        let values: std::vec::Vec<f32> = (0..1000).map(|_| e.next_value()).collect();
        assert!(values.iter().all(|v| v.abs() == 0.2));
        let plus = values.iter().filter(|v| **v > 0.0).count();
        assert!((400..600).contains(&plus), "{plus} of 1000 positive");
        // Bits hold for BIT_DECISIONS decisions.
        assert!(values.chunks(2).all(|c| c[0] == c[1]));
        assert!(!e.is_active());
        assert_eq!(e.next_value(), 0.0);
        let mut again = Excitation::prbs(0.2, 1000, 7);
        let same: std::vec::Vec<f32> = (0..1000).map(|_| again.next_value()).collect();
        assert_eq!(values, same);
        let mut other = Excitation::prbs(0.2, 1000, 8);
        let differ: std::vec::Vec<f32> = (0..1000).map(|_| other.next_value()).collect();
        assert_ne!(values, differ);
    }

    #[test]
    fn the_lfsr_is_maximal_length() {
        let mut s = lfsr_start(0);
        let start = s;
        let mut period = 0u32;
        loop {
            let bit = ((s >> 14) ^ (s >> 13)) & 1;
            s = ((s << 1) | bit) & 0x7fff;
            period += 1;
            if s == start {
                break;
            }
        }
        assert_eq!(period, 32_767);
    }

    #[test]
    fn unusable_settings_excite_nothing() {
        for e in [
            Excitation::prbs(f32::NAN, 10, 1),
            Excitation::prbs(-0.1, 10, 1),
            Excitation::prbs(0.1, 0, 1),
        ] {
            assert!(!e.is_active());
        }
        assert!(Excitation::prbs(0.1, 1, u32::MAX).is_active());
    }
}
