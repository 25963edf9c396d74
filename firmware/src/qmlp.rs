//! A fixed-point multilayer perceptron that takes its weights as data: the kernel the exported
//! policy runs on, with no heap, no floats inside the network and no policy baked in.
//!
//! Number format: every tensor is an integer with a power-of-two scale, `value = q · 2^-frac`
//! (the CMSIS-NN q7/q15 and ESP-DL approach), so requantising between layers is a rounding
//! shift. Activations are `i16`; weights `i8` (q7) or `i16` (q15); accumulators `i32` for q7
//! (|x·w| < 2^22, so 2^9 terms fit) and `i64` for q15. Rounding is round-half-up
//! (`(acc + 2^(s-1)) >> s`), and every narrowing saturates. tanh is a 257-entry table over
//! [0, 8] in Q15 with linear interpolation (odd symmetry for negative inputs): its error is below
//! 1.25e-4 (≈ 4 LSB of Q15: h²/8·max|tanh''| = 9.4e-5 from interpolation plus rounding), see
//! the test.

/// Fractional bits of the tanh table's argument.
pub const TANH_ARG_FRAC: u32 = 12;
/// tanh(x) for x = k/32, k = 0..=256, in Q15 (rounded; 1.0 saturates to 32767).
pub static TANH_TABLE: [i16; 257] = tanh_table();

const fn tanh_table() -> [i16; 257] {
    // Built at compile time from the series-free identity tanh(x) = 1 − 2/(e^{2x} + 1), with
    // e^{2x} from a const-evaluable Taylor expansion of e^{y/2^k} squared k times.
    let mut t = [0i16; 257];
    let mut k = 0;
    while k < 257 {
        let x = k as f64 / 32.0;
        let e = exp_const(2.0 * x);
        let v = 1.0 - 2.0 / (e + 1.0);
        let q = v * 32768.0 + 0.5;
        t[k] = if q >= 32767.0 { 32767 } else { q as i16 };
        k += 1;
    }
    t
}

const fn exp_const(y: f64) -> f64 {
    // e^y = (e^{y/1024})^1024; the Taylor series of e^{y/1024} (|y/1024| < 0.016) converges to
    // f64 precision in 8 terms.
    let z = y / 1024.0;
    let mut term = 1.0;
    let mut sum = 1.0;
    let mut n = 1;
    while n < 12 {
        term = term * z / n as f64;
        sum += term;
        n += 1;
    }
    let mut r = sum;
    let mut i = 0;
    while i < 10 {
        r *= r;
        i += 1;
    }
    r
}

/// tanh of `x` in Q12, as Q15.
#[inline]
pub fn tanh_q(x: i32) -> i16 {
    let neg = x < 0;
    let a = x.unsigned_abs();
    // 1/32 per table step = 2^(12-5) Q12 units per step.
    let idx = (a >> 7) as usize;
    let v = if idx >= 256 {
        32767
    } else {
        let frac = (a & 0x7f) as i32;
        let lo = i32::from(TANH_TABLE[idx]);
        let hi = i32::from(TANH_TABLE[idx + 1]);
        lo + (((hi - lo) * frac + 64) >> 7)
    };
    if neg { -v as i16 } else { v as i16 }
}

/// Rounding arithmetic shift by `s` (left for negative `s`), saturated to `i16`.
#[inline]
pub fn requantize(acc: i64, s: i32) -> i16 {
    let v = if s > 0 {
        (acc + (1i64 << (s - 1))) >> s
    } else {
        acc << (-s)
    };
    v.clamp(i64::from(i16::MIN), i64::from(i16::MAX)) as i16
}

/// A layer's weights, stored `[d_out][d_in]` (each output's inputs contiguous).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QWeights<'a> {
    /// 8-bit weights, i32 accumulation.
    Q7(&'a [i8]),
    /// 16-bit weights, i64 accumulation.
    Q15(&'a [i16]),
}

/// What follows a layer's accumulation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QActivation {
    /// tanh, output Q15.
    Tanh,
    /// ReLU, output with `out_frac` fractional bits.
    Relu {
        /// Fractional bits of the output.
        out_frac: u8,
    },
    /// None (the output layer), output with `out_frac` fractional bits.
    Linear {
        /// Fractional bits of the output.
        out_frac: u8,
    },
}

impl QActivation {
    /// Fractional bits of this activation's output.
    pub const fn out_frac(self) -> u8 {
        match self {
            Self::Tanh => 15,
            Self::Relu { out_frac } | Self::Linear { out_frac } => out_frac,
        }
    }
}

/// One fully connected layer in fixed point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QLayer<'a> {
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
    /// Weights, `d_out × d_in`.
    pub weights: QWeights<'a>,
    /// Biases, one per output, with `bias_frac` fractional bits.
    pub bias: &'a [i32],
    /// Fractional bits of the biases.
    pub bias_frac: u8,
    /// Fractional bits of the accumulator: the input's plus the weights'.
    pub acc_frac: u8,
    /// The activation and the output format.
    pub activation: QActivation,
}

/// Why a fixed-point network cannot run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QError {
    /// A layer's weight or bias count does not match its shape, layers do not chain, or a q15
    /// weight is −32768 (the kernel sums pairs of products in i32, which needs |w| ≤ 32767).
    Shape {
        /// The layer.
        layer: usize,
    },
    /// The caller's buffers are too small.
    Buffer,
}

impl<'a> QLayer<'a> {
    fn check(&self, layer: usize) -> Result<(), QError> {
        let n = match self.weights {
            QWeights::Q7(w) => w.len(),
            QWeights::Q15(w) => {
                if w.contains(&i16::MIN) {
                    return Err(QError::Shape { layer });
                }
                w.len()
            }
        };
        if n != self.d_in * self.d_out
            || self.bias.len() != self.d_out
            || self.bias_frac > self.acc_frac + 32
        {
            return Err(QError::Shape { layer });
        }
        Ok(())
    }

    /// `out = act(W·x + b)` for one input vector.
    pub fn forward(&self, x: &[i16], out: &mut [i16]) {
        let n = self.d_out.min(out.len());
        let out = &mut out[..n];
        let x = &x[..self.d_in.min(x.len())];
        let bias_shift = i32::from(self.acc_frac) - i32::from(self.bias_frac);
        let bias = |b: &i32| {
            let b = i64::from(*b);
            if bias_shift >= 0 {
                b << bias_shift
            } else {
                b >> (-bias_shift)
            }
        };
        match self.weights {
            // All-i32 path: |Σx·w| ≤ 2^22·256 = 2^30 fits, and a bias that would overflow the
            // sum takes the i64 path; on RV32 this avoids 64-bit shifts and adds per output.
            QWeights::Q7(w) if bias_shift == 0 && self.d_in <= 256 => {
                for ((y, row), b) in out.iter_mut().zip(w.chunks_exact(self.d_in)).zip(self.bias) {
                    let dot = dot_q7(x, row);
                    *y = match dot.checked_add(*b) {
                        Some(acc) => self.finish32(acc),
                        None => self.finish(i64::from(dot) + i64::from(*b)),
                    };
                }
            }
            QWeights::Q7(w) => {
                for ((y, row), b) in out.iter_mut().zip(w.chunks_exact(self.d_in)).zip(self.bias) {
                    *y = self.finish(i64::from(dot_q7(x, row)) + bias(b));
                }
            }
            QWeights::Q15(w) => {
                for ((y, row), b) in out.iter_mut().zip(w.chunks_exact(self.d_in)).zip(self.bias) {
                    *y = self.finish(dot_q15(x, row) + bias(b));
                }
            }
        }
    }

    /// [`Self::finish`] for an i32 accumulator, bit for bit (tested), without 64-bit arithmetic.
    #[inline(always)]
    fn finish32(&self, acc: i32) -> i16 {
        let shift_out = i32::from(self.acc_frac) - i32::from(self.activation.out_frac());
        match self.activation {
            QActivation::Tanh => {
                let s = i32::from(self.acc_frac) - TANH_ARG_FRAC as i32;
                tanh_q(round_shift32(acc, s))
            }
            QActivation::Relu { .. } => saturate16(round_shift32(acc.max(0), shift_out)),
            QActivation::Linear { .. } => saturate16(round_shift32(acc, shift_out)),
        }
    }

    /// The activation and requantisation of one accumulator.
    #[inline(always)]
    fn finish(&self, acc: i64) -> i16 {
        let shift_out = i32::from(self.acc_frac) - i32::from(self.activation.out_frac());
        match self.activation {
            QActivation::Tanh => {
                let s = i32::from(self.acc_frac) - TANH_ARG_FRAC as i32;
                let arg = if s > 0 {
                    (acc + (1i64 << (s - 1))) >> s
                } else {
                    acc << (-s)
                };
                tanh_q(arg.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32)
            }
            QActivation::Relu { .. } => requantize(acc.max(0), shift_out),
            QActivation::Linear { .. } => requantize(acc, shift_out),
        }
    }
}

/// `round(acc / 2^s)` half up (a saturating left shift for `s ≤ 0`), without overflow:
/// `((acc >> (s−1)) + 1) >> 1` equals `(acc + 2^(s−1)) >> s` for every `acc`.
#[inline(always)]
fn round_shift32(acc: i32, s: i32) -> i32 {
    if s > 0 {
        let s = s.min(32) as u32;
        ((acc >> (s - 1)) + 1) >> 1
    } else {
        let l = (-s).min(31) as u32;
        let v = i64::from(acc) << l;
        v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
    }
}

#[inline(always)]
fn saturate16(v: i32) -> i16 {
    v.clamp(i32::from(i16::MIN), i32::from(i16::MAX)) as i16
}

/// `Σ x·w` with i32 accumulation: |x·w| ≤ 2^22 and at most 2^9 terms, so it cannot overflow.
/// Unrolled by four by hand: RV32 cores (the ESP32-C3) have no SIMD and LLVM does not unroll
/// this loop for them, so the loop overhead per MAC drops from 3 instructions to under 1.
#[inline(always)]
fn dot_q7(x: &[i16], w: &[i8]) -> i32 {
    let (xc, xr) = x.as_chunks::<4>();
    let (wc, wr) = w.as_chunks::<4>();
    let mut s = 0i32;
    for (a, b) in xc.iter().zip(wc) {
        s += i32::from(a[0]) * i32::from(b[0])
            + i32::from(a[1]) * i32::from(b[1])
            + i32::from(a[2]) * i32::from(b[2])
            + i32::from(a[3]) * i32::from(b[3]);
    }
    for (a, b) in xr.iter().zip(wr) {
        s += i32::from(*a) * i32::from(*b);
    }
    s
}

/// `Σ x·w` with i64 accumulation. Each i16·i16 product is below 2^30 in magnitude because
/// [`QMlp::validate`] refuses a q15 weight of −32768, so two products are summed in i32 before
/// the (on RV32, five-instruction) 64-bit add.
#[inline(always)]
fn dot_q15(x: &[i16], w: &[i16]) -> i64 {
    let (xc, xr) = x.as_chunks::<4>();
    let (wc, wr) = w.as_chunks::<4>();
    let mut s = 0i64;
    for (a, b) in xc.iter().zip(wc) {
        let p0 = i32::from(a[0]) * i32::from(b[0]) + i32::from(a[1]) * i32::from(b[1]);
        let p1 = i32::from(a[2]) * i32::from(b[2]) + i32::from(a[3]) * i32::from(b[3]);
        s += i64::from(p0) + i64::from(p1);
    }
    for (a, b) in xr.iter().zip(wr) {
        s += i64::from(i32::from(*a) * i32::from(*b));
    }
    s
}

/// A fixed-point MLP over borrowed layers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QMlp<'a> {
    /// The layers, input first.
    pub layers: &'a [QLayer<'a>],
    /// Fractional bits of the input.
    pub input_frac: u8,
}

impl<'a> QMlp<'a> {
    /// Checks shapes and chaining; run once at start-up.
    pub fn validate(&self) -> Result<(), QError> {
        for (k, l) in self.layers.iter().enumerate() {
            l.check(k)?;
            if k > 0 && self.layers[k - 1].d_out != l.d_in {
                return Err(QError::Shape { layer: k });
            }
        }
        if self.layers.is_empty() {
            return Err(QError::Shape { layer: 0 });
        }
        Ok(())
    }

    /// The widest layer (input included): each of the two scratch halves needs this many.
    pub fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.d_out.max(l.d_in))
            .max()
            .unwrap_or(0)
    }

    /// Multiply-accumulates per forward pass.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.d_in * l.d_out).sum()
    }

    /// One forward pass (on a network [`QMlp::validate`] accepted): `input` (with `input_frac`
    /// bits) into `out` (the last layer's format),
    /// using `scratch` of at least `2·max_width` values.
    pub fn forward(
        &self,
        input: &[i16],
        out: &mut [i16],
        scratch: &mut [i16],
    ) -> Result<(), QError> {
        let w = self.max_width();
        let Some(last) = self.layers.last() else {
            return Err(QError::Shape { layer: 0 });
        };
        if scratch.len() < 2 * w || input.len() < self.layers[0].d_in || out.len() < last.d_out {
            return Err(QError::Buffer);
        }
        let (a, b) = scratch.split_at_mut(w);
        a[..self.layers[0].d_in].copy_from_slice(&input[..self.layers[0].d_in]);
        let (mut src, mut dst) = (a, &mut b[..w]);
        for l in self.layers {
            l.forward(&src[..l.d_in], &mut dst[..l.d_out]);
            core::mem::swap(&mut src, &mut dst);
        }
        out[..last.d_out].copy_from_slice(&src[..last.d_out]);
        Ok(())
    }
}

/// A policy for the chip: observation (f32, from the sensing pipeline) → normalise and
/// quantise → fixed-point MLP → action in [−1, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QPolicy<'a> {
    /// The network.
    pub mlp: QMlp<'a>,
    /// Per-observation mean of the training normaliser (0 without one).
    pub obs_mean: &'a [f32],
    /// Per-observation `1/sqrt(var + ε)` (1 without a normaliser).
    pub obs_inv_std: &'a [f32],
    /// Normalised observations are clipped to ±this, as in training.
    pub obs_clip: f32,
    /// Action bounds (the Gaussian mean is clipped to them).
    pub action_low: f32,
    /// Upper action bound.
    pub action_high: f32,
}

impl<'a> QPolicy<'a> {
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_mean.len()
    }

    /// The action for `obs`, using `input` (≥ obs_dim) and `scratch` (≥ 2·max_width) buffers.
    /// Normalisation happens in the input conversion: one multiply per observation, exact
    /// including the clip, and every input reaches the network at the same scale.
    pub fn act(&self, obs: &[f32], input: &mut [i16], scratch: &mut [i16]) -> Result<f32, QError> {
        let n = self.obs_dim();
        if obs.len() < n || input.len() < n || self.obs_inv_std.len() != n {
            return Err(QError::Buffer);
        }
        let scale = (1u32 << self.mlp.input_frac) as f32;
        for i in 0..n {
            let z = (obs[i] - self.obs_mean[i]) * self.obs_inv_std[i];
            // A NaN sample becomes the mean, not a wild action; max/min (not `clamp`) cannot
            // panic whatever the clip holds.
            let z = if z.is_nan() {
                0.0
            } else {
                z.max(-self.obs_clip).min(self.obs_clip)
            };
            // Round half away from zero with a saturating cast: no libm call (soft float on RV32).
            let v = z * scale;
            let q = (if v >= 0.0 { v + 0.5 } else { v - 0.5 }) as i32;
            input[i] = q.clamp(-32768, 32767) as i16;
        }
        let mut out = [0i16; 1];
        self.mlp.forward(&input[..n], &mut out, scratch)?;
        let frac = self.mlp.layers[self.mlp.layers.len() - 1]
            .activation
            .out_frac();
        // 2^−frac built from its bits (exact): a multiply instead of a soft-float division.
        let unit = f32::from_bits((127 - u32::from(frac)) << 23);
        let a = f32::from(out[0]) * unit;
        Ok(a.max(self.action_low).min(self.action_high))
    }
}

/// Declares `pub static POLICY` from an exported policy's data, so that files `epersist export`
/// writes carry numbers and names of arrays only — the kernel's types and fields are spelled out
/// here, once. The exporter writes the invocation; the arrays `W0`, `B0`, …, `OBS_MEAN` and
/// `OBS_INV_STD` are its `static`s.
///
/// ```
/// static W0: [i16; 2] = [16384, -16384];
/// static B0: [i32; 1] = [0];
/// static OBS_MEAN: [f32; 2] = [0.0, 0.0];
/// static OBS_INV_STD: [f32; 2] = [1.0, 1.0];
/// epersist_firmware::q_policy! {
///     format: Q15,
///     input_frac: 12,
///     layers: [(2, 1, W0, B0, 26, 26, linear(12))],
///     obs_mean: OBS_MEAN,
///     obs_inv_std: OBS_INV_STD,
///     obs_clip: 10.0,
///     action: (-1.0, 1.0),
/// }
/// assert_eq!(POLICY.obs_dim(), 2);
/// ```
#[macro_export]
macro_rules! q_policy {
    (
        format: $format:ident,
        input_frac: $input_frac:expr,
        layers: [$(($d_in:expr, $d_out:expr, $w:ident, $b:ident, $bias_frac:expr, $acc_frac:expr, $act:ident $(($out:expr))?)),+ $(,)?],
        obs_mean: $mean:ident,
        obs_inv_std: $inv_std:ident,
        obs_clip: $clip:expr,
        action: ($low:expr, $high:expr) $(,)?
    ) => {
        static LAYERS: [$crate::qmlp::QLayer<'static>; $crate::q_policy!(@count $($w)+)] = [$(
            $crate::qmlp::QLayer {
                d_in: $d_in,
                d_out: $d_out,
                weights: $crate::qmlp::QWeights::$format(&$w),
                bias: &$b,
                bias_frac: $bias_frac,
                acc_frac: $acc_frac,
                activation: $crate::q_policy!(@act $act $($out)?),
            }
        ),+];
        /// The exported policy.
        pub static POLICY: $crate::qmlp::QPolicy<'static> = $crate::qmlp::QPolicy {
            mlp: $crate::qmlp::QMlp {
                layers: &LAYERS,
                input_frac: $input_frac,
            },
            obs_mean: &$mean,
            obs_inv_std: &$inv_std,
            obs_clip: $clip,
            action_low: $low,
            action_high: $high,
        };
    };
    (@count $($x:ident)+) => { <[()]>::len(&[$($crate::q_policy!(@unit $x)),+]) };
    (@unit $x:ident) => { () };
    (@act tanh) => { $crate::qmlp::QActivation::Tanh };
    (@act relu $out:expr) => { $crate::qmlp::QActivation::Relu { out_frac: $out } };
    (@act linear $out:expr) => { $crate::qmlp::QActivation::Linear { out_frac: $out } };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tanh_table_is_accurate_to_four_lsb() {
        let mut worst = 0.0f64;
        for k in -40000..=40000 {
            let x = k as f64 / 4096.0;
            let got = f64::from(tanh_q(k)) / 32768.0;
            worst = worst.max((got - libm::tanh(x)).abs());
        }
        assert!(worst < 1.25e-4, "max error {worst}");
        assert_eq!(tanh_q(i32::MAX), 32767);
        assert_eq!(tanh_q(i32::MIN + 1), -32767);
    }

    #[test]
    fn requantize_rounds_and_saturates() {
        assert_eq!(requantize(3, 1), 2); // 1.5 → 2
        assert_eq!(requantize(-3, 1), -1); // −1.5 → −1 (half up)
        assert_eq!(requantize(1 << 40, 1), i16::MAX);
        assert_eq!(requantize(-(1 << 40), 1), i16::MIN);
        assert_eq!(requantize(5, -2), 20);
    }

    #[test]
    fn a_hand_built_network_computes_what_it_should() {
        // y = tanh(0.5·x0 − 0.25·x1 + 0.125), then z = 2·y (linear, Q12 out).
        static W0: [i8; 2] = [64, -32]; // Q7: 0.5, −0.25
        static B0: [i32; 1] = [1 << 12]; // 0.125 at 15 bits
        static W1: [i8; 1] = [64]; // 2.0 at 5 fractional bits
        static B1: [i32; 1] = [0];
        static LAYERS: [QLayer<'static>; 2] = [
            QLayer {
                d_in: 2,
                d_out: 1,
                weights: QWeights::Q7(&W0),
                bias: &B0,
                bias_frac: 15,
                acc_frac: 8 + 7,
                activation: QActivation::Tanh,
            },
            QLayer {
                d_in: 1,
                d_out: 1,
                weights: QWeights::Q7(&W1),
                bias: &B1,
                bias_frac: 20,
                acc_frac: 15 + 5,
                activation: QActivation::Linear { out_frac: 12 },
            },
        ];
        let mlp = QMlp {
            layers: &LAYERS,
            input_frac: 8,
        };
        mlp.validate().unwrap();
        let (x0, x1) = (1.0f64, 0.5f64);
        let input = [(x0 * 256.0) as i16, (x1 * 256.0) as i16];
        let mut out = [0i16; 1];
        let mut scratch = [0i16; 4];
        mlp.forward(&input, &mut out, &mut scratch).unwrap();
        let want = 2.0 * libm::tanh(0.5 * x0 - 0.25 * x1 + 0.125);
        assert!(
            (f64::from(out[0]) / 4096.0 - want).abs() < 1e-3,
            "{} vs {want}",
            out[0]
        );
        assert_eq!(mlp.macs(), 3);
        assert_eq!(
            mlp.forward(&input, &mut out, &mut [0i16; 1]),
            Err(QError::Buffer)
        );
    }

    #[test]
    fn the_i32_path_equals_the_i64_path() {
        // Every activation, output exponent and fraction, at the accumulator's edges and at
        // 4,000 pseudo-random values (xorshift64, fixed seed).
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let mut accs = [i32::MIN + 1, -1, 0, 1, i32::MAX - 1].to_vec();
        for _ in 0..4000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            accs.push((x as i32).max(i32::MIN + 1));
        }
        for kind in 0u8..3 {
            for out in 0u8..16 {
                let activation = match kind {
                    0 => QActivation::Tanh,
                    1 => QActivation::Relu { out_frac: out },
                    _ => QActivation::Linear { out_frac: out },
                };
                for frac in 0u8..31 {
                    let l = QLayer {
                        bias_frac: frac,
                        acc_frac: frac,
                        activation,
                        ..layer(1, QWeights::Q7(&[0]), &[0])
                    };
                    for &acc in accs.iter().step_by(if kind == 0 { 1 } else { 7 }) {
                        assert_eq!(
                            l.finish32(acc),
                            l.finish(i64::from(acc)),
                            "{acc} {frac} {activation:?}"
                        );
                    }
                }
            }
        }
    }

    /// A one-output layer with zero biases and a linear Q0 output.
    fn layer<'a>(d_in: usize, weights: QWeights<'a>, bias: &'a [i32]) -> QLayer<'a> {
        QLayer {
            d_in,
            d_out: 1,
            weights,
            bias,
            bias_frac: 0,
            acc_frac: 0,
            activation: QActivation::Linear { out_frac: 0 },
        }
    }

    #[test]
    fn a_q15_weight_of_minus_32768_is_refused() {
        let l = [layer(2, QWeights::Q15(&[i16::MIN, 1]), &[0])];
        let m = QMlp {
            layers: &l,
            input_frac: 0,
        };
        assert_eq!(m.validate(), Err(QError::Shape { layer: 0 }));
    }

    #[test]
    fn mismatched_shapes_are_refused() {
        let l = [layer(2, QWeights::Q7(&[1, 2, 3]), &[0])];
        let m = QMlp {
            layers: &l,
            input_frac: 0,
        };
        assert_eq!(m.validate(), Err(QError::Shape { layer: 0 }));
    }
}
