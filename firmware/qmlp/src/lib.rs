//! A fixed-point multilayer perceptron that takes its weights as data: the kernel an exported
//! policy runs on, with no heap, no floats inside the network, no policy baked in and no
//! dependency, so that any microcontroller crate can run a policy `epersist export` wrote by
//! depending on this crate alone (the robot's firmware uses it too).
//!
//! Number format: every tensor is an integer with a power-of-two scale, `value = q · 2^-frac`
//! (the CMSIS-NN q7/q15 and ESP-DL approach), so requantising between layers is a rounding
//! shift. Activations are `i16`; weights `i8` (q7) or `i16` (q15); accumulators `i32` in both:
//! [`QMlp::validate`] refuses a row whose worst case `|b| + 2^15·Σ|w|` does not fit, so the
//! kernel never needs 64-bit arithmetic (five instructions per add on RV32); the exporter picks
//! the weight scale that fits (q15 gives up a few of its bits on wide layers). Rounding is round-half-up
//! (`(acc + 2^(s-1)) >> s`), and every narrowing saturates. tanh takes a Q15 argument and is a
//! 1025-entry table over [0, 8] in Q15 with linear interpolation (odd symmetry for negative
//! inputs): its error is below 1.5 LSB of Q15 (h²/8·max|tanh''| = 5.9e-6 from interpolation
//! plus rounding), see the test.

#![no_std]

/// Fractional bits of the tanh table's argument: Q15, so that rounding the pre-activation costs
/// no more than the table's own rounding (Q12 arguments cost 1.2e-4, the largest error of a
/// tanh layer, enough to flip a discrete policy's near-equal choices).
pub const TANH_ARG_FRAC: u32 = 15;
/// Table steps per unit of the argument (a power of two: 2^7).
const TANH_STEP_BITS: u32 = 7;
/// Entries of [`TANH_TABLE`]: [0, 8] in steps of 1/128.
pub const TANH_ENTRIES: usize = (8 << TANH_STEP_BITS) + 1;
/// tanh(x) for x = k/128, k = 0..=1024, in Q15 (rounded; 1.0 saturates to 32767).
pub static TANH_TABLE: [i16; TANH_ENTRIES] = tanh_table();

const fn tanh_table() -> [i16; TANH_ENTRIES] {
    // Built at compile time from the series-free identity tanh(x) = 1 − 2/(e^{2x} + 1), with
    // e^{2x} from a const-evaluable Taylor expansion of e^{y/2^k} squared k times.
    let mut t = [0i16; TANH_ENTRIES];
    let mut k = 0;
    while k < TANH_ENTRIES {
        let x = k as f64 / (1u32 << TANH_STEP_BITS) as f64;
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

/// tanh of `x` in Q15 ([`TANH_ARG_FRAC`]), as Q15.
#[inline]
pub fn tanh_q(x: i32) -> i16 {
    const SHIFT: u32 = TANH_ARG_FRAC - TANH_STEP_BITS;
    let neg = x < 0;
    let a = x.unsigned_abs();
    // 1/128 per table step = 2^(15-7) Q15 units per step.
    let idx = (a >> SHIFT) as usize;
    let v = if idx >= TANH_ENTRIES - 1 {
        32767
    } else {
        let frac = (a & ((1 << SHIFT) - 1)) as i32;
        let lo = i32::from(TANH_TABLE[idx]);
        let hi = i32::from(TANH_TABLE[idx + 1]);
        lo + (((hi - lo) * frac + (1 << (SHIFT - 1))) >> SHIFT)
    };
    if neg { -v as i16 } else { v as i16 }
}

/// Output rows the kernel computes together: each input is loaded once per block of four rows,
/// so a MAC costs a weight load, a multiply and an add (RV32IMC has no SIMD and no
/// multiply-accumulate). The exporter lays the weights out for it ([`weight_index`]).
pub const BLOCK: usize = 4;

/// Where weight `(row, col)` of a `d_out × d_in` layer lies in the kernel's layout: the rows in
/// blocks of [`BLOCK`], each block interleaved by input (`w[r][c], w[r+1][c], …, w[r][c+1]`),
/// then the last `d_out mod BLOCK` rows one after another.
pub const fn weight_index(d_in: usize, d_out: usize, row: usize, col: usize) -> usize {
    let full = d_out / BLOCK * BLOCK;
    if row < full {
        (row / BLOCK) * BLOCK * d_in + col * BLOCK + row % BLOCK
    } else {
        full * d_in + (row - full) * d_in + col
    }
}

/// The largest magnitude of an `i16` input: the accumulator bound [`QMlp::validate`] checks.
const X_MAX: i64 = 1 << 15;

/// A layer's weights in the kernel's layout ([`weight_index`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QWeights<'a> {
    /// 8-bit weights.
    Q7(&'a [i8]),
    /// 16-bit weights.
    Q15(&'a [i16]),
}

impl QWeights<'_> {
    fn len(&self) -> usize {
        match self {
            Self::Q7(w) => w.len(),
            Self::Q15(w) => w.len(),
        }
    }

    fn abs(&self, k: usize) -> i64 {
        match self {
            Self::Q7(w) => i64::from(w[k]).abs(),
            Self::Q15(w) => i64::from(w[k]).abs(),
        }
    }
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
    /// Weights, `d_out × d_in` in the kernel's layout.
    pub weights: QWeights<'a>,
    /// Biases, one per output, at the accumulator's scale.
    pub bias: &'a [i32],
    /// Fractional bits of the accumulator: the input's plus the weights'.
    pub acc_frac: u8,
    /// The activation and the output format.
    pub activation: QActivation,
}

/// Why a fixed-point network cannot run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QError {
    /// A layer's weight or bias count does not match its shape, a layer is empty, or layers do
    /// not chain.
    Shape {
        /// The layer.
        layer: usize,
    },
    /// A row's worst case (`|bias| + 2^15·Σ|w|`) does not fit the `i32` accumulator.
    Overflow {
        /// The layer.
        layer: usize,
    },
    /// The caller's buffers are too small.
    Buffer,
}

/// Weight types the kernel multiplies with.
trait Weight: Copy {
    fn widen(self) -> i32;
}

impl Weight for i8 {
    #[inline(always)]
    fn widen(self) -> i32 {
        i32::from(self)
    }
}

impl Weight for i16 {
    #[inline(always)]
    fn widen(self) -> i32 {
        i32::from(self)
    }
}

impl<'a> QLayer<'a> {
    fn check(&self, layer: usize) -> Result<(), QError> {
        if self.d_in == 0
            || self.d_out == 0
            || self.weights.len() != self.d_in * self.d_out
            || self.bias.len() != self.d_out
        {
            return Err(QError::Shape { layer });
        }
        // Every partial sum is bounded by the row's worst case, so i32 arithmetic is exact.
        for (row, b) in self.bias.iter().enumerate() {
            let w: i64 = (0..self.d_in)
                .map(|c| {
                    self.weights
                        .abs(weight_index(self.d_in, self.d_out, row, c))
                })
                .sum();
            if i64::from(*b).abs() + X_MAX * w > i64::from(i32::MAX) {
                return Err(QError::Overflow { layer });
            }
        }
        Ok(())
    }

    /// `out = act(W·x + b)` for one input vector (`x` of `d_in` values, `out` of `d_out`).
    pub fn forward(&self, x: &[i16], out: &mut [i16]) -> Result<(), QError> {
        let (Some(x), Some(out)) = (x.get(..self.d_in), out.get_mut(..self.d_out)) else {
            return Err(QError::Buffer);
        };
        let acc = i32::from(self.acc_frac);
        // The activation is chosen once per layer, not per output.
        match self.activation {
            QActivation::Tanh => {
                let s = acc - TANH_ARG_FRAC as i32;
                self.rows(x, out, |a| tanh_q(round_shift32(a, s)));
            }
            QActivation::Relu { out_frac } => {
                let s = acc - i32::from(out_frac);
                self.rows(x, out, |a| saturate16(round_shift32(a.max(0), s)));
            }
            QActivation::Linear { out_frac } => {
                let s = acc - i32::from(out_frac);
                self.rows(x, out, |a| saturate16(round_shift32(a, s)));
            }
        }
        Ok(())
    }

    #[inline(always)]
    fn rows(&self, x: &[i16], out: &mut [i16], finish: impl Fn(i32) -> i16) {
        match self.weights {
            QWeights::Q7(w) => rows(x, w, self.bias, out, finish),
            QWeights::Q15(w) => rows(x, w, self.bias, out, finish),
        }
    }
}

/// Every output of one layer: the blocks of [`BLOCK`] rows, then the remaining rows.
#[inline(always)]
fn rows<W: Weight>(x: &[i16], w: &[W], bias: &[i32], out: &mut [i16], finish: impl Fn(i32) -> i16) {
    let d_in = x.len();
    if d_in == 0 {
        return;
    }
    let full = out.len() / BLOCK * BLOCK;
    let (wb, wr) = w.split_at((full * d_in).min(w.len()));
    let (ob, or) = out.split_at_mut(full);
    let (bb, br) = bias.split_at(full.min(bias.len()));
    for ((blk, y), b) in wb
        .chunks_exact(BLOCK * d_in)
        .zip(ob.as_chunks_mut::<BLOCK>().0)
        .zip(bb.as_chunks::<BLOCK>().0)
    {
        for (y, a) in y.iter_mut().zip(block(x, blk, *b)) {
            *y = finish(a);
        }
    }
    for ((row, y), b) in wr.chunks_exact(d_in).zip(or).zip(br) {
        *y = finish(b.wrapping_add(dot(x, row)));
    }
}

/// `acc[k] + Σ_c x[c]·w[c·BLOCK + k]` for one block of rows, two inputs per step. The sums
/// cannot overflow on a validated layer; wrapping keeps an unvalidated one from panicking.
#[inline(always)]
fn block<W: Weight>(x: &[i16], w: &[W], mut acc: [i32; BLOCK]) -> [i32; BLOCK] {
    let (xc, xt) = x.as_chunks::<2>();
    let (wc, wt) = w.as_chunks::<{ 2 * BLOCK }>();
    for (xs, ws) in xc.iter().zip(wc) {
        let (x0, x1) = (i32::from(xs[0]), i32::from(xs[1]));
        for (k, a) in acc.iter_mut().enumerate() {
            *a = a
                .wrapping_add(x0.wrapping_mul(ws[k].widen()))
                .wrapping_add(x1.wrapping_mul(ws[BLOCK + k].widen()));
        }
    }
    for (xs, ws) in xt.iter().zip(wt.as_chunks::<BLOCK>().0) {
        let x0 = i32::from(*xs);
        for (k, a) in acc.iter_mut().enumerate() {
            *a = a.wrapping_add(x0.wrapping_mul(ws[k].widen()));
        }
    }
    acc
}

/// `Σ x·w` for one row stored on its own, unrolled by four (LLVM does not unroll it for RV32).
#[inline(always)]
fn dot<W: Weight>(x: &[i16], w: &[W]) -> i32 {
    let (xc, xr) = x.as_chunks::<4>();
    let (wc, wr) = w.as_chunks::<4>();
    let mut s = 0i32;
    for (a, b) in xc.iter().zip(wc) {
        let p = (0..4).fold(0i32, |p, k| {
            p.wrapping_add(i32::from(a[k]).wrapping_mul(b[k].widen()))
        });
        s = s.wrapping_add(p);
    }
    for (a, b) in xr.iter().zip(wr) {
        s = s.wrapping_add(i32::from(*a).wrapping_mul(b.widen()));
    }
    s
}

/// `round(acc / 2^s)` half up (a saturating left shift for `s ≤ 0`), without overflow:
/// `(acc >> s) + bit s−1 of acc` equals `(acc + 2^(s−1)) >> s` for every `acc`.
#[inline(always)]
fn round_shift32(acc: i32, s: i32) -> i32 {
    if s > 0 {
        let s = s.min(32) as u32;
        (acc >> (s - 1) >> 1) + ((acc >> (s - 1)) & 1)
    } else {
        let l = (-s).min(31) as u32;
        let v = i64::from(acc) << l;
        v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
    }
}

/// [`round_shift32`] for `i64`.
#[inline(always)]
fn round_shift64(v: i64, s: u32) -> i64 {
    if s == 0 {
        v
    } else {
        let s = s.min(64);
        (v >> (s - 1) >> 1) + ((v >> (s - 1)) & 1)
    }
}

#[inline(always)]
fn saturate16(v: i32) -> i16 {
    v.clamp(i32::from(i16::MIN), i32::from(i16::MAX)) as i16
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
    /// Checks shapes, chaining and the accumulator bound; run once at start-up.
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
        let d_out = self.layers.last().map_or(0, |l| l.d_out);
        if out.len() < d_out {
            return Err(QError::Buffer);
        }
        out[..d_out].copy_from_slice(self.forward_in(input, scratch)?);
        Ok(())
    }

    /// [`QMlp::forward`] leaving the outputs in `scratch`: the slice of it that holds them.
    pub fn forward_in<'s>(
        &self,
        input: &[i16],
        scratch: &'s mut [i16],
    ) -> Result<&'s [i16], QError> {
        let w = self.max_width();
        let Some(last) = self.layers.last() else {
            return Err(QError::Shape { layer: 0 });
        };
        if scratch.len() < 2 * w || input.len() < self.layers[0].d_in {
            return Err(QError::Buffer);
        }
        let (a, b) = scratch.split_at_mut(w);
        a[..self.layers[0].d_in].copy_from_slice(&input[..self.layers[0].d_in]);
        let (mut src, mut dst) = (a, &mut b[..w]);
        for l in self.layers {
            l.forward(src, dst)?;
            core::mem::swap(&mut src, &mut dst);
        }
        Ok(&src[..last.d_out])
    }
}

/// How one observation becomes a network input, in integers only (no soft-float call on the
/// chip): `q = round(x·2^frac)` read off the `f32`'s bits, then
/// `z = round((q·scale − offset) / 2^shift)`, which is `(x − mean)·inv_std` at the network's
/// input scale; the exporter picks `frac` so the unclipped range fits `i32` with a 2× margin
/// and `scale` with 31 bits, finer than the `f32` arithmetic it replaces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QInput {
    /// Fractional bits the raw value is read at (negative for huge ranges).
    pub frac: i8,
    /// The normaliser's `inv_std`, scaled by `2^(shift + input_frac − frac)`.
    pub scale: i32,
    /// The normaliser's `mean·inv_std`, scaled by `2^(shift + input_frac)`.
    pub offset: i64,
    /// The final rounding shift.
    pub shift: u8,
}

impl QInput {
    /// The network input for `x`: the normalised value, clipped to `±clip`; 0 (the mean) for NaN.
    #[inline]
    pub fn convert(&self, x: f32, clip: i16) -> i16 {
        let Some(q) = to_fixed(x, i32::from(self.frac)) else {
            return 0;
        };
        let z = round_shift64(
            i64::from(q) * i64::from(self.scale) - self.offset,
            u32::from(self.shift),
        );
        let c = i64::from(clip);
        z.clamp(-c, c) as i16
    }
}

/// `round(x·2^frac)` (half away from zero), saturated to `±i32::MAX`, from the bits of `x`;
/// `None` for NaN.
#[inline]
pub fn to_fixed(x: f32, frac: i32) -> Option<i32> {
    let bits = x.to_bits();
    let biased = ((bits >> 23) & 0xff) as i32;
    let m = bits & 0x7f_ffff;
    if biased == 0xff && m != 0 {
        return None;
    }
    // |x| = mant·2^(e − 150), subnormals without the implicit bit; infinity saturates below.
    let (mant, e) = if biased == 0 {
        (m, 1)
    } else {
        (m | 0x80_0000, biased)
    };
    let sh = e - 150 + frac;
    let mag = if biased == 0xff {
        i32::MAX as u32
    } else if sh >= 0 {
        if sh >= 31 || mant > (i32::MAX as u32) >> sh {
            if mant == 0 { 0 } else { i32::MAX as u32 }
        } else {
            mant << sh
        }
    } else {
        let r = (-sh) as u32;
        if r > 31 {
            0
        } else {
            (mant + (1 << (r - 1))) >> r
        }
    };
    let mag = mag as i32;
    Some(if bits >> 31 == 1 { -mag } else { mag })
}

/// `v·2^−frac` as `f32`, exactly (an `i16` has 16 significant bits), built from its bits.
#[inline]
pub fn from_fixed(v: i16, frac: u8) -> f32 {
    if v == 0 {
        return 0.0;
    }
    let sign = if v < 0 { 1u32 << 31 } else { 0 };
    let a = u32::from(v.unsigned_abs());
    let top = 31 - a.leading_zeros(); // a ∈ [2^top, 2^(top+1))
    let mant = (a << (23 - top)) & 0x7f_ffff;
    let e = 127 + top as i32 - i32::from(frac);
    if e <= 0 {
        // Below f32's normal range (frac > 126): never produced by the exporter.
        return 0.0;
    }
    f32::from_bits(sign | ((e as u32) << 23) | mant)
}

/// Most outputs a policy's last layer may have (the actions of a continuous policy, the choices
/// of a discrete one), as the exporter allows.
pub const MAX_OUTPUTS: usize = 32;

/// How the network's outputs become the action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QHead<'a> {
    /// Continuous actions: output `i` is the Gaussian mean of action `i`, clipped to bounds
    /// `(low, high)` at the output layer's scale.
    Box(&'a [(i16, i16)]),
    /// One discrete action: the index of the largest output (the first on ties), as the float
    /// policy's arg-max.
    Argmax,
}

/// A policy for the chip: observation (f32, from the sensing pipeline) → normalise and
/// quantise ([`QInput`]) → fixed-point MLP → action ([`QHead`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QPolicy<'a> {
    /// The network.
    pub mlp: QMlp<'a>,
    /// One conversion per observation.
    pub inputs: &'a [QInput],
    /// Normalised inputs are clipped to ±this (the training clip, at the input scale).
    pub input_clip: i16,
    /// How the outputs become the action.
    pub head: QHead<'a>,
}

impl<'a> QPolicy<'a> {
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.inputs.len()
    }

    /// Values of one action: the continuous actions, or 1 (the discrete index).
    pub fn action_dim(&self) -> usize {
        match self.head {
            QHead::Box(bounds) => bounds.len(),
            QHead::Argmax => 1,
        }
    }

    /// The first action value for `obs` (a one-output continuous policy's action, a discrete
    /// policy's index), using `input` (≥ obs_dim) and `scratch` (≥ 2·max_width) buffers.
    pub fn act(&self, obs: &[f32], input: &mut [i16], scratch: &mut [i16]) -> Result<f32, QError> {
        let mut action = [0.0f32; 1];
        self.act_into(obs, input, scratch, &mut action)?;
        Ok(action[0])
    }

    /// The whole action for `obs` into `action` (≥ [`QPolicy::action_dim`] values): each
    /// continuous action clipped to its bounds, or the arg-max index as an integer-valued `f32`.
    pub fn act_into(
        &self,
        obs: &[f32],
        input: &mut [i16],
        scratch: &mut [i16],
        action: &mut [f32],
    ) -> Result<(), QError> {
        let n = self.obs_dim();
        let (Some(obs), Some(input)) = (obs.get(..n), input.get_mut(..n)) else {
            return Err(QError::Buffer);
        };
        let Some(last) = self.mlp.layers.last() else {
            return Err(QError::Shape { layer: 0 });
        };
        let d_out = last.d_out;
        if action.len() < self.action_dim() {
            return Err(QError::Buffer);
        }
        for ((z, x), c) in input.iter_mut().zip(obs).zip(self.inputs) {
            *z = c.convert(*x, self.input_clip);
        }
        let out = self.mlp.forward_in(input, scratch)?;
        match self.head {
            QHead::Box(bounds) => {
                if bounds.len() != d_out {
                    return Err(QError::Shape {
                        layer: self.mlp.layers.len() - 1,
                    });
                }
                let frac = last.activation.out_frac();
                for ((a, o), (lo, hi)) in action.iter_mut().zip(out).zip(bounds) {
                    *a = from_fixed((*o).max(*lo).min(*hi), frac);
                }
            }
            QHead::Argmax => {
                let mut best = 0;
                for (i, o) in out.iter().enumerate() {
                    if *o > out[best] {
                        best = i;
                    }
                }
                action[0] = best as f32;
            }
        }
        Ok(())
    }
}

/// Declares `pub static POLICY` from an exported policy's data, so that files `epersist export`
/// writes carry numbers and names of arrays only — the kernel's types and fields are spelled out
/// here, once. The exporter writes the invocation; the arrays `W0`, `B0`, … are its `static`s,
/// and each input is `(frac, scale, offset, shift)` ([`QInput`]). The head is `action: (low,
/// high)` for one continuous action, `actions: [(low, high), …]` for several, or `argmax` for
/// a discrete one ([`QHead`]).
///
/// ```
/// static W0: [i16; 2] = [16384, -16384];
/// static B0: [i32; 1] = [0];
/// epersist_qmlp::q_policy! {
///     format: Q15,
///     input_frac: 12,
///     layers: [(2, 1, W0, B0, 26, linear(12))],
///     inputs: [(20, 1 << 30, 0, 38), (20, 1 << 30, 0, 38)],
///     input_clip: 32767,
///     action: (-4096, 4096),
/// }
/// assert_eq!(POLICY.obs_dim(), 2);
/// ```
///
/// A discrete policy of three choices:
///
/// ```
/// static W0: [i16; 6] = [16384, -16384, 0, 8192, 0, -8192];
/// static B0: [i32; 3] = [0, 0, 1 << 20];
/// epersist_qmlp::q_policy! {
///     format: Q15,
///     input_frac: 12,
///     layers: [(2, 3, W0, B0, 26, linear(12))],
///     inputs: [(20, 1 << 30, 0, 38), (20, 1 << 30, 0, 38)],
///     input_clip: 32767,
///     argmax,
/// }
/// let (mut input, mut scratch) = ([0i16; 2], [0i16; 6]);
/// // At the origin only the third output's bias is positive.
/// assert_eq!(POLICY.act(&[0.0, 0.0], &mut input, &mut scratch), Ok(2.0));
/// ```
#[macro_export]
macro_rules! q_policy {
    (
        format: $format:ident,
        input_frac: $input_frac:expr,
        layers: [$(($d_in:expr, $d_out:expr, $w:ident, $b:ident, $acc_frac:expr, $act:ident $(($out:expr))?)),+ $(,)?],
        inputs: [$(($frac:expr, $scale:expr, $offset:expr, $shift:expr)),+ $(,)?],
        input_clip: $clip:expr,
        $($head:tt)+
    ) => {
        static LAYERS: [$crate::QLayer<'static>; $crate::q_policy!(@count $($w)+)] = [$(
            $crate::QLayer {
                d_in: $d_in,
                d_out: $d_out,
                weights: $crate::QWeights::$format(&$w),
                bias: &$b,
                acc_frac: $acc_frac,
                activation: $crate::q_policy!(@act $act $($out)?),
            }
        ),+];
        static INPUTS: [$crate::QInput; $crate::q_policy!(@count $($frac)+)] = [$(
            $crate::QInput { frac: $frac, scale: $scale, offset: $offset, shift: $shift }
        ),+];
        /// The exported policy.
        pub static POLICY: $crate::QPolicy<'static> = $crate::QPolicy {
            mlp: $crate::QMlp {
                layers: &LAYERS,
                input_frac: $input_frac,
            },
            inputs: &INPUTS,
            input_clip: $clip,
            head: $crate::q_policy!(@head $($head)+),
        };
    };
    (@head action: ($low:expr, $high:expr) $(,)?) => { $crate::QHead::Box(&[($low, $high)]) };
    (@head actions: [$(($low:expr, $high:expr)),+ $(,)?] $(,)?) => {
        $crate::QHead::Box(&[$(($low, $high)),+])
    };
    (@head argmax $(,)?) => { $crate::QHead::Argmax };
    (@count $($x:tt)+) => { <[()]>::len(&[$($crate::q_policy!(@unit $x)),+]) };
    (@unit $x:tt) => { () };
    (@act tanh) => { $crate::QActivation::Tanh };
    (@act relu $out:expr) => { $crate::QActivation::Relu { out_frac: $out } };
    (@act linear $out:expr) => { $crate::QActivation::Linear { out_frac: $out } };
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::{vec, vec::Vec};

    /// xorshift64: a fixed pseudo-random stream for the property tests.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn below(&mut self, n: u64) -> i64 {
            (self.next() % n) as i64
        }
    }

    #[test]
    fn the_tanh_table_is_accurate_to_one_and_a_half_lsb() {
        // Interpolation (h²/8·max|tanh''| = 5.9e-6 at h = 1/128) plus the table's and the
        // result's rounding (half an LSB each, 1.5e-5): below 1.5 LSB of Q15.
        let mut worst = 0.0f64;
        for k in (-320_000..=320_000).step_by(7) {
            let x = k as f64 / 32768.0;
            let got = f64::from(tanh_q(k)) / 32768.0;
            worst = worst.max((got - libm::tanh(x)).abs());
        }
        assert!(worst < 1.5 / 32768.0, "max error {worst}");
        assert_eq!(tanh_q(i32::MAX), 32767);
        assert_eq!(tanh_q(i32::MIN + 1), -32767);
    }

    #[test]
    fn rounding_shifts_round_half_up_and_saturate() {
        assert_eq!(round_shift32(3, 1), 2); // 1.5 → 2
        assert_eq!(round_shift32(-3, 1), -1); // −1.5 → −1 (half up)
        assert_eq!(round_shift32(5, -2), 20);
        assert_eq!(round_shift32(1 << 30, -4), i32::MAX);
        assert_eq!(round_shift32(i32::MIN, 40), 0);
        assert_eq!(round_shift64(-5, 1), -2);
        assert_eq!(round_shift64(i64::MAX, 1), 1 << 62);
        assert_eq!(round_shift32(i32::MAX, 1), 1 << 30);
        assert_eq!(round_shift32(i32::MIN, 1), -(1 << 30));
        assert_eq!(saturate16(70000), i16::MAX);
    }

    #[test]
    fn a_hand_built_network_computes_what_it_should() {
        // y = tanh(0.5·x0 − 0.25·x1 + 0.125), then z = 2·y (linear, Q12 out).
        static W0: [i8; 2] = [64, -32]; // Q7: 0.5, −0.25
        static B0: [i32; 1] = [1 << 12]; // 0.125 at the accumulator's 15 bits
        static W1: [i8; 1] = [64]; // 2.0 at 5 fractional bits
        static B1: [i32; 1] = [0];
        static LAYERS: [QLayer<'static>; 2] = [
            QLayer {
                d_in: 2,
                d_out: 1,
                weights: QWeights::Q7(&W0),
                bias: &B0,
                acc_frac: 8 + 7,
                activation: QActivation::Tanh,
            },
            QLayer {
                d_in: 1,
                d_out: 1,
                weights: QWeights::Q7(&W1),
                bias: &B1,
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

    /// The layer as arithmetic says it should be: row-major weights, i64 sums,
    /// `(acc + 2^(s−1)) >> s`, saturation.
    fn reference(l: &QLayer<'_>, w: &[i64], x: &[i16]) -> Vec<i16> {
        (0..l.d_out)
            .map(|r| {
                let acc = i64::from(l.bias[r])
                    + (0..l.d_in)
                        .map(|c| w[r * l.d_in + c] * i64::from(x[c]))
                        .sum::<i64>();
                let shift = |s: i64| {
                    if s > 0 {
                        (acc + (1 << (s - 1))) >> s
                    } else {
                        acc << -s
                    }
                };
                let acc_frac = i64::from(l.acc_frac);
                match l.activation {
                    // The kernel's shift to the argument saturates to `i32` (a left one can
                    // overflow when the accumulator has fewer than 15 fractional bits).
                    QActivation::Tanh => tanh_q(
                        shift(acc_frac - TANH_ARG_FRAC as i64)
                            .clamp(i64::from(i32::MIN), i64::from(i32::MAX))
                            as i32,
                    ),
                    QActivation::Relu { out_frac } => {
                        let v = if acc > 0 {
                            shift(acc_frac - i64::from(out_frac))
                        } else {
                            0
                        };
                        v.clamp(-32768, 32767) as i16
                    }
                    QActivation::Linear { out_frac } => {
                        shift(acc_frac - i64::from(out_frac)).clamp(-32768, 32767) as i16
                    }
                }
            })
            .collect()
    }

    #[test]
    fn the_blocked_kernel_computes_the_reference_layer() {
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        let widths = [1usize, 2, 3, 4, 5, 7, 8, 9, 32, 33];
        for q15 in [false, true] {
            for &d_in in &widths {
                for &d_out in &widths {
                    for trial in 0..3 {
                        // Largest |w| that keeps every row within the accumulator bound.
                        let cap = ((i64::from(i32::MAX) / 2) / (X_MAX * d_in as i64)).min(if q15 {
                            32767
                        } else {
                            127
                        });
                        let rm: Vec<i64> = (0..d_in * d_out)
                            .map(|_| rng.below(2 * cap as u64 + 1) - cap)
                            .collect();
                        let mut w7 = vec![0i8; d_in * d_out];
                        let mut w15 = vec![0i16; d_in * d_out];
                        for r in 0..d_out {
                            for c in 0..d_in {
                                let k = weight_index(d_in, d_out, r, c);
                                w7[k] = rm[r * d_in + c] as i8;
                                w15[k] = rm[r * d_in + c] as i16;
                            }
                        }
                        let bias: Vec<i32> = (0..d_out)
                            .map(|_| rng.below(1 << 24) as i32 - (1 << 23))
                            .collect();
                        let activation = match trial {
                            0 => QActivation::Tanh,
                            1 => QActivation::Relu { out_frac: 9 },
                            _ => QActivation::Linear { out_frac: 13 },
                        };
                        let l = QLayer {
                            d_in,
                            d_out,
                            weights: if q15 {
                                QWeights::Q15(&w15)
                            } else {
                                QWeights::Q7(&w7)
                            },
                            bias: &bias,
                            acc_frac: 11 + rng.below(16) as u8,
                            activation,
                        };
                        l.check(0).unwrap();
                        let x: Vec<i16> = (0..d_in)
                            .map(|k| match k % 5 {
                                0 => i16::MIN,
                                1 => i16::MAX,
                                _ => rng.next() as i16,
                            })
                            .collect();
                        let mut out = vec![0i16; d_out];
                        l.forward(&x, &mut out).unwrap();
                        assert_eq!(out, reference(&l, &rm, &x), "{d_in}→{d_out} q15={q15}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_layer_that_could_overflow_the_accumulator_is_refused() {
        // 2^15·3·32767 > 2^31: the second row could overflow.
        let w = [1i16, 1, 1, 32767, 32767, 32767];
        let l = [QLayer {
            d_in: 3,
            d_out: 2,
            weights: QWeights::Q15(&w),
            bias: &[0, 0],
            acc_frac: 0,
            activation: QActivation::Linear { out_frac: 0 },
        }];
        let m = QMlp {
            layers: &l,
            input_frac: 0,
        };
        assert_eq!(m.validate(), Err(QError::Overflow { layer: 0 }));
        // A bias near the limit with small weights overflows too.
        let l = [QLayer {
            bias: &[i32::MAX, 0],
            weights: QWeights::Q15(&[1, 1, 1, 1, 1, 1]),
            ..l[0]
        }];
        let m = QMlp { layers: &l, ..m };
        assert_eq!(m.validate(), Err(QError::Overflow { layer: 0 }));
    }

    #[test]
    fn mismatched_or_empty_shapes_are_refused() {
        let one = |weights, bias, d_in| QLayer {
            d_in,
            d_out: 1,
            weights,
            bias,
            acc_frac: 0,
            activation: QActivation::Linear { out_frac: 0 },
        };
        for l in [
            one(QWeights::Q7(&[1, 2, 3]), &[0], 2),
            one(QWeights::Q7(&[]), &[0], 0),
            one(QWeights::Q7(&[1, 2]), &[], 2),
        ] {
            let l = [l];
            let m = QMlp {
                layers: &l,
                input_frac: 0,
            };
            assert_eq!(m.validate(), Err(QError::Shape { layer: 0 }));
        }
        let m = QMlp {
            layers: &[],
            input_frac: 0,
        };
        assert_eq!(m.validate(), Err(QError::Shape { layer: 0 }));
    }

    #[test]
    fn to_fixed_rounds_the_f32_exactly() {
        let mut rng = Rng(7);
        let special = [
            0.0f32,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -2.5,
            f32::MIN_POSITIVE,
            1e-45,
            -1e-45,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            3.0e9,
        ];
        for frac in -40..=70 {
            for k in 0..600 {
                let x = if k < special.len() {
                    special[k]
                } else {
                    // Random bits: every exponent and mantissa, NaNs skipped.
                    let v = f32::from_bits(rng.next() as u32);
                    if v.is_nan() { continue } else { v }
                };
                let want = (f64::from(x) * 2f64.powi(frac))
                    .round()
                    .clamp(-f64::from(i32::MAX), f64::from(i32::MAX))
                    as i32;
                assert_eq!(to_fixed(x, frac), Some(want), "{x:e} at {frac}");
            }
        }
        assert_eq!(to_fixed(f32::NAN, 10), None);
        assert_eq!(to_fixed(-f32::NAN, 10), None);
    }

    #[test]
    fn from_fixed_is_exact() {
        for v in i16::MIN..=i16::MAX {
            for frac in [0u8, 1, 7, 12, 15, 30] {
                let want = f32::from(v) / 2f32.powi(i32::from(frac));
                assert_eq!(from_fixed(v, frac).to_bits(), want.to_bits(), "{v} {frac}");
            }
        }
    }

    #[test]
    fn an_input_is_normalised_clipped_and_nan_becomes_the_mean() {
        // mean 0.25, inv_std 4, input Q12: read at frac 20, shift 30.
        let (frac, shift, input_frac) = (20i32, 30u32, 12i32);
        let c = QInput {
            frac: frac as i8,
            scale: (4.0 * 2f64.powi(shift as i32 + input_frac - frac)) as i32,
            offset: (0.25 * 4.0 * 2f64.powi(shift as i32 + input_frac)) as i64,
            shift: shift as u8,
        };
        let clip = 5 << 12;
        for x in [0.25f32, 0.5, -0.3, 1.0, 1.4, 2.0, -7.0] {
            let want = ((f64::from(x) - 0.25) * 4.0).clamp(-5.0, 5.0) * 4096.0;
            let got = f64::from(c.convert(x, clip));
            assert!((got - want).abs() <= 0.5, "{x}: {got} vs {want}");
        }
        assert_eq!(c.convert(f32::NAN, clip), 0);
        assert_eq!(c.convert(f32::INFINITY, clip), clip);
        assert_eq!(c.convert(f32::NEG_INFINITY, clip), -clip);
    }
}
