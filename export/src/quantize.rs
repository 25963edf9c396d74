//! Checkpoint → fixed-point policy → Rust source for the firmware.
//!
//! Choices (see also `epersist_firmware::qmlp`):
//! - **Power-of-two scales per tensor**: requantisation is a rounding shift, no multiplier.
//! - **The normaliser is folded into the input conversion**, not into the first layer's weights:
//!   `(obs − mean)·inv_std` is linear, so folding it into W₁ would be exact, but the per-input
//!   scales differ by 15× or more (pitch in radians against rate in rad/s), and one weight
//!   exponent for the folded W₁ would leave the small rows with 3–4 fewer bits in q7. Converting
//!   each observation once keeps every input at one scale and the clip exact; the conversion is
//!   integer-only ([`QInput`]: the f32's bits read at a per-input scale, one 32×32-bit multiply),
//!   since soft-float arithmetic cost more than the whole network on the chip.
//! - **Input format**: from the largest normalised value seen on the calibration (rollout)
//!   states with a 25 % margin, or ±clip without calibration; values beyond saturate.
//! - **Weights**: the largest exponent at which the layer's largest |w| fits `i8`/`i16` and
//!   every row's worst case `|b| + 2^15·Σ|w|` fits the kernel's `i32` accumulator (q7 always
//!   fits up to 512 inputs; q15 gives up bits on wide layers: 1–3 on the 32-wide ones).
//! - **Biases**: `i32` at the accumulator's exponent.
//! - **Layout**: rows in blocks of four, interleaved by input (`epersist_firmware::qmlp::weight_index`).
//! - **tanh layers** output Q15 (|tanh| < 1). **ReLU and the output layer** take their
//!   exponent from the calibration states' activations with a 25 % margin (without calibration:
//!   interval bounds from the input range, never saturating).

use std::fmt::Write as _;

use epersist_firmware::LoopConfig;
use epersist_firmware::qmlp::{
    MAX_OUTPUTS, QActivation, QHead, QInput, QLayer, QMlp, QPolicy, QWeights, weight_index,
};

use epersist_checkpoint::checkpoint::{ActionSpec, Checkpoint};
use epersist_checkpoint::mlp::{Activation, MlpScratch};
use epersist_checkpoint::policy::Policy;

/// Weight precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QFormat {
    /// 8-bit weights.
    Q7,
    /// 16-bit weights.
    Q15,
}

impl QFormat {
    /// The name as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Q7 => "q7",
            Self::Q15 => "q15",
        }
    }

    fn max_weight(self) -> f64 {
        match self {
            Self::Q7 => 127.0,
            Self::Q15 => 32767.0,
        }
    }

    fn weight_bytes(self) -> usize {
        match self {
            Self::Q7 => 1,
            Self::Q15 => 2,
        }
    }
}

impl std::str::FromStr for QFormat {
    type Err = QuantizeError;
    fn from_str(s: &str) -> Result<Self, QuantizeError> {
        match s {
            "q7" => Ok(Self::Q7),
            "q15" => Ok(Self::Q15),
            other => Err(QuantizeError::UnknownFormat(other.into())),
        }
    }
}

/// One quantised layer, owning its data.
#[derive(Debug, Clone, PartialEq)]
pub struct QLayerData {
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
    /// Weights in the kernel's layout (`weight_index`), in the format's range.
    pub weights: Vec<i16>,
    /// Biases at the accumulator's scale.
    pub bias: Vec<i32>,
    /// Fractional bits of the accumulator.
    pub acc_frac: u8,
    /// Activation and output format.
    pub activation: QActivation,
}

/// A quantised policy, owning its data; [`Quantized::with_policy`] lends it to the kernel.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantized {
    /// Weight precision.
    pub format: QFormat,
    /// The layers.
    pub layers: Vec<QLayerData>,
    /// Fractional bits of the network input.
    pub input_frac: u8,
    /// Normaliser mean per observation.
    pub obs_mean: Vec<f32>,
    /// Normaliser `1/sqrt(var + ε)` per observation.
    pub obs_inv_std: Vec<f32>,
    /// Normalised observations are clipped to ±this.
    pub obs_clip: f32,
    /// The integer conversion of each observation (from the normaliser).
    pub inputs: Vec<QInput>,
    /// `obs_clip` at the input scale.
    pub input_clip: i16,
    /// How the outputs become the action.
    pub head: HeadData,
}

/// How a quantised policy's outputs become its action ([`QHead`], owning its data).
#[derive(Debug, Clone, PartialEq)]
pub enum HeadData {
    /// Continuous actions: each output clipped to its bounds.
    Box {
        /// Lower bounds.
        low: Vec<f32>,
        /// Upper bounds.
        high: Vec<f32>,
        /// The bounds at the output layer's scale.
        q: Vec<(i16, i16)>,
    },
    /// One discrete action: the arg-max of `n` outputs.
    Argmax {
        /// Choices.
        n: usize,
    },
}

/// Why a checkpoint cannot be quantised.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QuantizeError {
    /// The policy has more outputs than the kernel runs.
    #[error("the policy has {0} outputs; the kernel runs at most {MAX_OUTPUTS}")]
    Action(usize),
    /// A weight or calibration value is not finite.
    #[error("{0} is not finite")]
    NonFinite(String),
    /// A layer's weights are too large for any scale the accumulator bound allows.
    #[error("layer {0}'s weights are too large for the kernel's i32 accumulator at any scale")]
    TooLarge(usize),
    /// The checkpoint's network cannot be read.
    #[error(transparent)]
    Content(#[from] epersist_checkpoint::ContentError),
    /// The policy cannot run in the firmware's loop (not a robot policy, no contract, an
    /// observation the firmware does not compute, a contract it refuses).
    #[error("{0}")]
    Contract(String),
    /// An exported source's `LOOP_WORDS` cannot be read back.
    #[error("{0}")]
    Source(String),
    /// A weight format other than q7 or q15.
    #[error("unknown format `{0}`: expected q7 or q15")]
    UnknownFormat(String),
}

fn exponent_for(max_abs: f64, limit: f64) -> i32 {
    if max_abs <= 0.0 || !max_abs.is_finite() {
        return 15;
    }
    (limit / max_abs).log2().floor() as i32
}

/// Quantises the deterministic policy of `ck`. `calibration` holds observations from rollouts
/// (raw, before normalisation); without it, worst-case ranges are used.
pub fn quantize(
    ck: &Checkpoint,
    format: QFormat,
    calibration: Option<&[Vec<f32>]>,
) -> Result<Quantized, QuantizeError> {
    quantize_policy(&Policy::from_checkpoint(ck)?, format, calibration)
}

/// Quantises `policy` (any environment's: continuous actions of up to [`MAX_OUTPUTS`]
/// dimensions, or a discrete choice among as many). `calibration` holds observations from
/// rollouts (raw, before normalisation); without it, worst-case ranges are used.
pub fn quantize_policy(
    policy: &Policy,
    format: QFormat,
    calibration: Option<&[Vec<f32>]>,
) -> Result<Quantized, QuantizeError> {
    let outputs = policy.action_spec().actor_outputs();
    if outputs > MAX_OUTPUTS {
        return Err(QuantizeError::Action(outputs));
    }
    let actor = policy.actor().clone();
    let d_obs = actor.d_in();
    if let Some(s) = calibration.and_then(|c| c.iter().find(|s| s.len() != d_obs)) {
        return Err(QuantizeError::Source(format!(
            "a calibration state has {} values, the policy reads {d_obs}",
            s.len()
        )));
    }
    let (mean, inv_std, clip) = match policy.normalizer() {
        Some((m, s, c)) => (m.to_vec(), s.to_vec(), c),
        None => (vec![0.0; d_obs], vec![1.0; d_obs], f32::MAX),
    };
    for (i, v) in mean.iter().chain(&inv_std).enumerate() {
        if !v.is_finite() {
            return Err(QuantizeError::NonFinite(format!("normaliser value {i}")));
        }
    }
    // Normalised calibration inputs and every layer's pre-activation range on them.
    let normalized: Vec<Vec<f32>> = match calibration {
        Some(states) => states
            .iter()
            .map(|s| {
                let mut z = vec![0.0; d_obs];
                policy.normalize(s, &mut z);
                z
            })
            .collect(),
        None => Vec::new(),
    };
    if normalized.iter().flatten().any(|v| !v.is_finite()) {
        return Err(QuantizeError::NonFinite("a calibration state".into()));
    }
    let in_max = if normalized.is_empty() {
        f64::from(clip.min(1e4))
    } else {
        1.25 * normalized
            .iter()
            .flatten()
            .fold(0.0f64, |m, v| m.max(f64::from(v.abs())))
    };
    let input_frac = exponent_for(in_max, 32767.0).clamp(0, 15);
    // Per-layer largest |pre-activation| on the calibration set, or interval bounds without it.
    let n_layers = actor.layers.len();
    let mut pre_max = vec![0.0f64; n_layers];
    if normalized.is_empty() {
        let mut bound = vec![in_max; d_obs];
        for (k, l) in actor.layers.iter().enumerate() {
            let next: Vec<f64> = (0..l.d_out)
                .map(|o| {
                    f64::from(l.bias[o].abs())
                        + (0..l.d_in)
                            .map(|i| f64::from(l.weight[i * l.d_out + o].abs()) * bound[i])
                            .sum::<f64>()
                })
                .collect();
            pre_max[k] = next.iter().fold(0.0, |a: f64, b| a.max(*b));
            bound = match actor.activation {
                Activation::Tanh if k + 1 < n_layers => next.iter().map(|v| v.min(1.0)).collect(),
                _ => next,
            };
        }
    } else {
        let mut scratch = MlpScratch::default();
        for z in &normalized {
            let pre = actor.pre_activations(z, &mut scratch);
            for (k, layer) in pre.iter().enumerate() {
                let m = layer.iter().fold(0.0f64, |a, v| a.max(f64::from(v.abs())));
                pre_max[k] = pre_max[k].max(1.25 * m);
            }
        }
    }
    let mut layers = Vec::with_capacity(n_layers);
    let mut frac_in = input_frac;
    for (k, l) in actor.layers.iter().enumerate() {
        if let Some(i) = l.weight.iter().chain(&l.bias).position(|v| !v.is_finite()) {
            return Err(QuantizeError::NonFinite(format!("layer {k} parameter {i}")));
        }
        let w_max = l
            .weight
            .iter()
            .fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        let last = k + 1 == n_layers;
        let activation = if !last && actor.activation == Activation::Tanh {
            QActivation::Tanh
        } else {
            let out_frac = exponent_for(pre_max[k], 32767.0).clamp(0, 15) as u8;
            if last {
                QActivation::Linear { out_frac }
            } else {
                QActivation::Relu { out_frac }
            }
        };
        // The finest weight scale whose rows all fit the accumulator bound.
        let mut w_frac = exponent_for(w_max, format.max_weight()).clamp(-8, 30);
        let (weights, bias, acc_frac) = loop {
            let acc_frac = frac_in + w_frac;
            if acc_frac < 0 {
                return Err(QuantizeError::TooLarge(k));
            }
            let (weights, bias) = quantize_layer(l, w_frac, acc_frac, format);
            if fits_accumulator(&weights, &bias, l.d_in) {
                break (weights, bias, acc_frac);
            }
            w_frac -= 1;
        };
        let mut laid = vec![0i16; weights.len()];
        for r in 0..l.d_out {
            for c in 0..l.d_in {
                laid[weight_index(l.d_in, l.d_out, r, c)] = weights[r * l.d_in + c];
            }
        }
        layers.push(QLayerData {
            d_in: l.d_in,
            d_out: l.d_out,
            weights: laid,
            bias,
            acc_frac: acc_frac as u8,
            activation,
        });
        frac_in = i32::from(activation.out_frac());
    }
    let inputs =
        mean.iter()
            .zip(&inv_std)
            .enumerate()
            .map(|(i, (m, s))| {
                input_conversion(f64::from(*m), f64::from(*s), f64::from(clip), input_frac)
                    .ok_or_else(|| {
                        QuantizeError::NonFinite(format!(
                            "observation {i}'s normaliser at the input scale"
                        ))
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
    let input_clip = (f64::from(clip) * 2f64.powi(input_frac))
        .round()
        .min(32767.0) as i16;
    let out_frac = i32::from(layers[n_layers - 1].activation.out_frac());
    let at_out = |a: f32| {
        (f64::from(a) * 2f64.powi(out_frac))
            .round()
            .clamp(-32768.0, 32767.0) as i16
    };
    let head = match policy.action_spec() {
        ActionSpec::Box { low, high } => HeadData::Box {
            q: low
                .iter()
                .zip(high)
                .map(|(l, h)| (at_out(*l), at_out(*h)))
                .collect(),
            low: low.clone(),
            high: high.clone(),
        },
        ActionSpec::Discrete { n } => HeadData::Argmax { n: *n },
    };
    Ok(Quantized {
        format,
        layers,
        input_frac: input_frac as u8,
        obs_mean: mean,
        obs_inv_std: inv_std,
        obs_clip: clip,
        inputs,
        input_clip,
        head,
    })
}

/// A layer's weights (row-major, `[d_out][d_in]`) at `w_frac` and biases at `acc_frac`,
/// rounded and saturated to the format and to `i32`.
fn quantize_layer(
    l: &epersist_checkpoint::mlp::Dense,
    w_frac: i32,
    acc_frac: i32,
    format: QFormat,
) -> (Vec<i16>, Vec<i32>) {
    let ws = 2f64.powi(w_frac);
    let mut weights = Vec::with_capacity(l.d_in * l.d_out);
    for o in 0..l.d_out {
        for i in 0..l.d_in {
            let q = (f64::from(l.weight[i * l.d_out + o]) * ws).round();
            weights.push(q.clamp(-format.max_weight(), format.max_weight()) as i16);
        }
    }
    let bs = 2f64.powi(acc_frac);
    let bias = l
        .bias
        .iter()
        .map(|b| {
            (f64::from(*b) * bs)
                .round()
                .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
        })
        .collect();
    (weights, bias)
}

/// Whether every row's worst case `|b| + 2^15·Σ|w|` fits `i32` (what the kernel's
/// `validate` checks).
fn fits_accumulator(weights: &[i16], bias: &[i32], d_in: usize) -> bool {
    weights.chunks(d_in.max(1)).zip(bias).all(|(row, b)| {
        let w: i64 = row.iter().map(|w| i64::from(*w).abs()).sum();
        // Strict: a bias saturated at i32::MAX by rounding does not fit either.
        i64::from(*b).abs() + (1 << 15) * w < i64::from(i32::MAX)
    })
}

/// The integer conversion of one observation with normaliser `mean`, `inv_std` and `clip`
/// (standard deviations) into an input with `input_frac` bits: the raw value is read at the
/// finest scale at which twice its unclipped range fits `i32` (`|mean| + reach/inv_std`, the
/// reach being the clip or what an `i16` input holds, whichever is less), so a value that
/// saturates there is clipped anyway; `scale` gets 31 bits. None when the normaliser cannot be
/// represented (a scale beyond `i32` at shift 0).
fn input_conversion(mean: f64, inv_std: f64, clip: f64, input_frac: i32) -> Option<QInput> {
    let reach = clip.min(32768.0 / 2f64.powi(input_frac));
    let range = if inv_std > 0.0 {
        mean.abs() + reach / inv_std
    } else {
        mean.abs() + 1.0
    };
    let frac = exponent_for(2.0 * range, f64::from(i32::MAX)).clamp(-100, 100);
    let unit = inv_std * 2f64.powi(input_frac - frac);
    let shift = if unit > 0.0 {
        exponent_for(unit, f64::from(i32::MAX)).clamp(0, 62)
    } else {
        0
    };
    let scaled = (unit * 2f64.powi(shift)).round();
    let offset = (mean * inv_std * 2f64.powi(shift + input_frac)).round();
    // |q·scale| < 2^62 and |offset| < 2^61 keep `QInput::convert`'s i64 arithmetic exact.
    if !(0.0..=f64::from(i32::MAX)).contains(&scaled) || offset.abs() >= 2f64.powi(61) {
        return None;
    }
    Some(QInput {
        frac: frac as i8,
        scale: scaled as i32,
        offset: offset as i64,
        shift: shift as u8,
    })
}

/// Owned weight storage in the kernel's types.
enum Store {
    Q7(Vec<i8>),
    Q15(Vec<i16>),
}

impl Quantized {
    /// Runs `f` with the kernel's view of this policy.
    pub fn with_policy<R>(&self, f: impl FnOnce(&QPolicy<'_>) -> R) -> R {
        let stores: Vec<Store> = self
            .layers
            .iter()
            .map(|l| match self.format {
                QFormat::Q7 => Store::Q7(l.weights.iter().map(|w| *w as i8).collect()),
                QFormat::Q15 => Store::Q15(l.weights.clone()),
            })
            .collect();
        let layers: Vec<QLayer<'_>> = self
            .layers
            .iter()
            .zip(&stores)
            .map(|(l, s)| QLayer {
                d_in: l.d_in,
                d_out: l.d_out,
                weights: match s {
                    Store::Q7(w) => QWeights::Q7(w),
                    Store::Q15(w) => QWeights::Q15(w),
                },
                bias: &l.bias,
                acc_frac: l.acc_frac,
                activation: l.activation,
            })
            .collect();
        let p = QPolicy {
            mlp: QMlp {
                layers: &layers,
                input_frac: self.input_frac,
            },
            inputs: &self.inputs,
            input_clip: self.input_clip,
            head: match &self.head {
                HeadData::Box { q, .. } => QHead::Box(q),
                HeadData::Argmax { .. } => QHead::Argmax,
            },
        };
        f(&p)
    }

    /// Multiply-accumulates per inference.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.d_in * l.d_out).sum()
    }

    /// Flash bytes of the policy data: weights, biases, input conversions and the tanh table.
    pub fn flash_bytes(&self) -> usize {
        let w: usize =
            self.layers.iter().map(|l| l.weights.len()).sum::<usize>() * self.format.weight_bytes();
        let b: usize = self.layers.iter().map(|l| l.bias.len() * 4).sum();
        let norm = self.inputs.len() * core::mem::size_of::<QInput>();
        w + b + norm + epersist_firmware::qmlp::TANH_ENTRIES * 2
    }

    /// RAM bytes one inference needs: the input buffer and the two scratch halves (`i16`).
    pub fn ram_bytes(&self) -> usize {
        (self.obs_mean.len() + 2 * self.max_width()) * 2
    }

    /// The widest layer.
    pub fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.d_in.max(l.d_out))
            .max()
            .unwrap_or(0)
    }

    /// Deterministic Rust source defining `POLICY` (a `QPolicy<'static>`) and its buffer sizes,
    /// for `include!` in a firmware crate; `kernel` is the crate whose `q_policy!` it invokes
    /// (`epersist_qmlp`, or `epersist_firmware` which re-exports it), `source` names where it
    /// came from (e.g. a content hash) and `extra` are further lines of items (e.g. the loop
    /// contract). Its fourth line is the SHA-256 of everything after it ([`check_source`]).
    pub fn to_rust(&self, kernel: &str, source: &str, extra: &[String]) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "// @generated by `epersist export` (format {}, epersist-export {}). Do not edit.",
            self.format.name(),
            env!("CARGO_PKG_VERSION")
        );
        let _ = writeln!(s, "// Source: {source}");
        let _ = writeln!(
            s,
            "// {} MACs per inference, {} bytes of flash data, {} bytes of RAM per inference.",
            self.macs(),
            self.flash_bytes(),
            self.ram_bytes()
        );
        let header = std::mem::take(&mut s);
        s.push('\n');
        let _ = writeln!(s, "/// Observation width.");
        let _ = writeln!(s, "pub const OBS_DIM: usize = {};", self.obs_mean.len());
        let _ = writeln!(
            s,
            "/// `i16` values of the input buffer `QPolicy::act` needs."
        );
        let _ = writeln!(s, "pub const INPUT_LEN: usize = {};", self.obs_mean.len());
        let _ = writeln!(
            s,
            "/// `i16` values of the scratch buffer `QPolicy::act` needs."
        );
        let _ = writeln!(
            s,
            "pub const SCRATCH_LEN: usize = {};",
            2 * self.max_width()
        );
        let _ = writeln!(s, "/// Multiply-accumulates per inference.");
        let _ = writeln!(s, "pub const MACS: usize = {};", self.macs());
        for line in extra {
            let _ = writeln!(s, "{line}");
        }
        let wty = match self.format {
            QFormat::Q7 => "i8",
            QFormat::Q15 => "i16",
        };
        for (k, l) in self.layers.iter().enumerate() {
            let _ = writeln!(s, "\nstatic W{k}: [{wty}; {}] = [", l.weights.len());
            for row in l.weights.chunks(16) {
                let line: Vec<String> = row.iter().map(|v| v.to_string()).collect();
                let _ = writeln!(s, "    {},", line.join(", "));
            }
            let _ = writeln!(s, "];");
            let _ = writeln!(s, "static B{k}: [i32; {}] = [", l.bias.len());
            for row in l.bias.chunks(8) {
                let line: Vec<String> = row.iter().map(|v| v.to_string()).collect();
                let _ = writeln!(s, "    {},", line.join(", "));
            }
            let _ = writeln!(s, "];");
        }
        let floats = |v: &[f32]| {
            v.iter()
                .map(|x| format!("{x:?}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        // Data only: the kernel's types live in the firmware's `q_policy!`.
        let _ = writeln!(
            s,
            "\n// The training normaliser the inputs encode (clip ±{:?} std):",
            self.obs_clip
        );
        let _ = writeln!(s, "// mean    [{}]", floats(&self.obs_mean));
        let _ = writeln!(s, "// inv_std [{}]", floats(&self.obs_inv_std));
        let _ = writeln!(s, "{kernel}::q_policy! {{");
        let _ = writeln!(
            s,
            "    format: {},",
            match self.format {
                QFormat::Q7 => "Q7",
                QFormat::Q15 => "Q15",
            }
        );
        let _ = writeln!(s, "    input_frac: {},", self.input_frac);
        let _ = writeln!(s, "    layers: [");
        for (k, l) in self.layers.iter().enumerate() {
            let act = match l.activation {
                QActivation::Tanh => "tanh".to_string(),
                QActivation::Relu { out_frac } => format!("relu({out_frac})"),
                QActivation::Linear { out_frac } => format!("linear({out_frac})"),
            };
            let _ = writeln!(
                s,
                "        ({}, {}, W{k}, B{k}, {}, {act}),",
                l.d_in, l.d_out, l.acc_frac
            );
        }
        let _ = writeln!(s, "    ],");
        let _ = writeln!(s, "    inputs: [");
        for c in &self.inputs {
            let _ = writeln!(
                s,
                "        ({}, {}, {}, {}),",
                c.frac, c.scale, c.offset, c.shift
            );
        }
        let _ = writeln!(s, "    ],");
        let _ = writeln!(s, "    input_clip: {},", self.input_clip);
        match &self.head {
            HeadData::Box { q, .. } if q.len() == 1 => {
                let _ = writeln!(s, "    action: ({}, {}),", q[0].0, q[0].1);
            }
            HeadData::Box { q, .. } => {
                let _ = writeln!(s, "    actions: [");
                for (lo, hi) in q {
                    let _ = writeln!(s, "        ({lo}, {hi}),");
                }
                let _ = writeln!(s, "    ],");
            }
            HeadData::Argmax { .. } => {
                let _ = writeln!(s, "    argmax,");
            }
        }
        let _ = writeln!(s, "}}");
        format!(
            "{header}{CONTENT_HASH_PREFIX}{}\n{s}",
            epersist_checkpoint::digest::sha256_hex(s.as_bytes())
        )
    }
}

/// The start of the line an exported source records its export check in (below its content
/// hash, so an edit of it is refused like any other).
pub const RECORD_PREFIX: &str = "// Export check: ";

/// Refuses an exported source that does not record a passed export check: one exported by an
/// older epersist, or written by hand. (The content hash, checked apart, covers the record.)
pub fn check_record(text: &str) -> Result<(), String> {
    match text.lines().find(|l| l.starts_with(RECORD_PREFIX)) {
        Some(l) if l[RECORD_PREFIX.len()..].starts_with("passed ") => Ok(()),
        Some(l) => Err(format!("its export check did not pass: {l}")),
        None => Err(
            "it records no export check (exported by an older epersist): export it again with `epersist export`, which measures the fixed-point error".into(),
        ),
    }
}

/// The fourth line of an exported source starts so; the SHA-256 of the text after that line
/// follows.
pub const CONTENT_HASH_PREFIX: &str = "// Content SHA-256 (the lines below): ";

/// Checks an exported source's content hash: any edit below its header (a weight, the loop
/// contract, the head) is refused, as the firmware build and `epersist-serve --policy` read it.
pub fn check_source(text: &str) -> Result<(), QuantizeError> {
    let bad = |why: &str| QuantizeError::Source(why.to_string());
    let at = text
        .find(&format!("\n{CONTENT_HASH_PREFIX}"))
        .ok_or_else(|| {
            bad("it has no content hash (exported by an older epersist): export it again")
        })?;
    let line = &text[at + 1..];
    let end = line
        .find('\n')
        .ok_or_else(|| bad("it ends after its content hash"))?;
    let recorded = &line[CONTENT_HASH_PREFIX.len()..end];
    let actual = epersist_checkpoint::digest::sha256_hex(&line.as_bytes()[end + 1..]);
    if recorded != actual {
        return Err(QuantizeError::Source(format!(
            "its content does not match its hash (sha256 {actual}, the file records {recorded}): it was edited or damaged after export; export it again"
        )));
    }
    Ok(())
}

/// FNV-1a 64-bit hash, to name a checkpoint's content in generated code (not for security).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Errors of the quantised policy against the float one on `states`, as fractions of each
/// action's range, over every continuous action: `(max, mean)`. A discrete policy has no such
/// error ([`argmax_agreement`] is its gate): `(0, 0)`.
pub fn action_errors(q: &Quantized, float: &Policy, states: &[Vec<f32>]) -> (f64, f64) {
    let HeadData::Box { low, high, .. } = &q.head else {
        return (0.0, 0.0);
    };
    let ranges: Vec<f64> = low
        .iter()
        .zip(high)
        .map(|(l, h)| f64::from(h - l).max(f64::MIN_POSITIVE))
        .collect();
    let mut float = float.clone();
    let mut a = vec![0.0f32; ranges.len()];
    let mut qa = vec![0.0f32; ranges.len()];
    let (mut max, mut sum, mut n) = (0.0f64, 0.0f64, 0usize);
    q.with_policy(|p| {
        let mut input = vec![0i16; p.obs_dim()];
        let mut scratch = vec![0i16; 2 * p.mlp.max_width()];
        let d_in = float.actor().d_in();
        for s in states {
            // A state of another width is as far off as an action can be.
            if s.len() != d_in {
                max = 1.0;
                sum += ranges.len() as f64;
                n += ranges.len();
                continue;
            }
            float.act(s, &mut a);
            if p.act_into(s, &mut input, &mut scratch, &mut qa).is_err() {
                qa.fill(f32::NAN);
            }
            for ((x, y), r) in qa.iter().zip(&a).zip(&ranges) {
                let e = (f64::from(*x) - f64::from(*y)).abs() / r;
                let e = if e.is_finite() { e } else { 1.0 };
                max = max.max(e);
                sum += e;
                n += 1;
            }
        }
    });
    (max, sum / n.max(1) as f64)
}

/// How a discrete policy's fixed-point choices compare with the float policy's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ArgmaxAgreement {
    /// States compared.
    pub states: usize,
    /// Fraction of them on which both choose the same action.
    pub agreement: f64,
    /// Disagreements on states that are not near-ties ([`NEAR_TIE`]): each one a real error.
    pub clear_disagreements: usize,
}

/// A state is a near-tie when the float policy's two most likely actions differ in probability
/// (softmax of its logits) by less than this: where a choice is that close, either is one the
/// float policy nearly made.
pub const NEAR_TIE: f32 = 0.01;

/// The fraction of the agreement gate: the fixed-point arg-max must equal the float one on at
/// least this share of the states, and every other state must be a near-tie.
pub const ARGMAX_AGREEMENT_TARGET: f64 = 0.999;

/// Compares the fixed-point and float arg-max on `states` (a discrete policy; `None` for a
/// continuous one).
pub fn argmax_agreement(
    q: &Quantized,
    float: &Policy,
    states: &[Vec<f32>],
) -> Option<ArgmaxAgreement> {
    let HeadData::Argmax { n } = q.head else {
        return None;
    };
    let actor = float.actor();
    let mut scratch = MlpScratch::default();
    let mut x = vec![0.0f32; actor.d_in()];
    let mut logits = vec![0.0f32; n];
    let (mut agree, mut clear) = (0usize, 0usize);
    q.with_policy(|p| {
        let mut input = vec![0i16; p.obs_dim()];
        let mut qscratch = vec![0i16; 2 * p.mlp.max_width()];
        let mut qa = [0.0f32];
        for s in states {
            if s.len() != x.len() {
                clear += 1;
                continue;
            }
            float.normalize(s, &mut x);
            actor.forward(&x, &mut logits, &mut scratch);
            let mut fa = [0.0f32];
            float.action_spec().deterministic_action(&logits, &mut fa);
            let ok = p.act_into(s, &mut input, &mut qscratch, &mut qa).is_ok();
            if ok && qa[0] == fa[0] {
                agree += 1;
                continue;
            }
            let mut sorted = logits.clone();
            sorted.sort_by(|a, b| b.total_cmp(a));
            let z: f32 = sorted.iter().map(|l| (l - sorted[0]).exp()).sum();
            // One choice only: no second to be near.
            let gap = sorted
                .get(1)
                .map_or(1.0, |second| (1.0 - (second - sorted[0]).exp()) / z);
            if !(ok && gap < NEAR_TIE) {
                clear += 1;
            }
        }
    });
    Some(ArgmaxAgreement {
        states: states.len(),
        agreement: agree as f64 / states.len().max(1) as f64,
        clear_disagreements: clear,
    })
}

/// Source of a policy for any microcontroller crate: it invokes `epersist_qmlp::q_policy!` and
/// names nothing else, so the crate depends on `epersist-qmlp` alone. `source` says where the
/// policy came from; `record` is its export check's line (`ExportCheck::record`).
pub fn policy_source(q: &Quantized, source: &str, record: &str) -> String {
    q.to_rust("epersist_qmlp", source, &[record.to_string()])
}

/// The loop contract a robot checkpoint's policy runs in on the chip: its typed `loop`, checked
/// against the network (the observation the firmware computes must be what the policy reads).
/// Refuses CartPole policies, version 1 files not yet converted, and policies that read more than
/// the firmware computes (simulated wheel encoders).
pub fn loop_of(ck: &Checkpoint) -> Result<LoopConfig, QuantizeError> {
    if ck.meta.env.name == "cartpole" {
        return Err(QuantizeError::Contract(
            "the checkpoint is a CartPole policy, not a robot policy".into(),
        ));
    }
    let Some(l) = ck.meta.loop_config else {
        return Err(QuantizeError::Contract(if ck.meta.format_version < 2 {
            "a format version 1 checkpoint has no typed loop contract: convert it with `epersist upgrade FILE` (it derives the contract from the training configuration the file carries)".into()
        } else {
            "the checkpoint carries no loop contract (`loop`): not a robot policy".into()
        }));
    };
    if l.observation.len() != ck.meta.env.obs_dim {
        return Err(QuantizeError::Contract(format!(
            "the policy reads {} observations but the firmware loop computes {} ({}): a policy that observes simulated wheel encoders cannot run on a robot without them",
            ck.meta.env.obs_dim,
            l.observation.len(),
            feature_list(&l)
        )));
    }
    l.validate()
        .map_err(|e| QuantizeError::Contract(format!("its loop contract: {e}")))?;
    Ok(l)
}

/// `pitch, pitch_rate, past_action 0, …` for messages and comments.
fn feature_list(l: &LoopConfig) -> String {
    l.observation
        .features()
        .iter()
        .map(|f| match f {
            epersist_firmware::Feature::PastAction(k) => format!("past_action {k}"),
            other => other.name().to_string(),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The firmware source for `q`, quantised from the checkpoint whose file bytes hash to
/// `content_hash` ([`fnv1a64`]), with the loop contract it was trained in as one `LOOP` const
/// (data: [`LoopConfig::encode`]'s words, decoded by the firmware at compile time; the settings
/// are spelled out in a comment above them) and `record`, its export check's line
/// (`ExportCheck::record`).
pub fn firmware_source(
    q: &Quantized,
    contract: &LoopConfig,
    content_hash: u64,
    calibration: &str,
    record: &str,
) -> String {
    let mut extra = vec![
        record.to_string(),
        "/// The loop contract the policy was trained in, as `epersist_firmware::LoopConfig::encode`"
            .to_string(),
        "/// writes it. In words:".to_string(),
    ];
    let json = serde_json::to_string_pretty(contract).unwrap_or_default();
    extra.extend(json.lines().map(|l| format!("/// {l}")));
    let words = contract
        .encode()
        .iter()
        .map(|w| format!("{w:#010x}"))
        .collect::<Vec<_>>();
    extra.push(format!(
        "pub const LOOP_WORDS: [u32; {}] = [\n    {},\n];",
        words.len(),
        words
            .chunks(8)
            .map(|c| c.join(", "))
            .collect::<Vec<_>>()
            .join(",\n    ")
    ));
    extra.push("/// The loop contract the board builds its control loop from.".to_string());
    extra.push(
        "pub const LOOP: epersist_firmware::LoopConfig = match epersist_firmware::LoopConfig::decode(&LOOP_WORDS) {\n    Ok(c) => c,\n    Err(_) => panic!(\"LOOP_WORDS: not a loop contract this firmware reads\"),\n};".to_string(),
    );
    q.to_rust(
        "epersist_firmware",
        &format!("checkpoint with FNV-1a-64 {content_hash:016x}; ranges from {calibration}"),
        &extra,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn the_integer_input_conversion_is_the_normaliser_to_one_lsb() {
        // (mean, inv_std, clip): the robot's scales, a large offset, a tiny and a huge spread.
        let cases = [
            (-0.0005, 17.27, 10.0),
            (0.037, 5.30, 10.0),
            (250.0, 0.01, 5.0),
            (-3.0, 1e4, 10.0),
            (0.0, 1e-4, 3.0),
        ];
        for (mean, inv_std, clip) in cases {
            for input_frac in [8, 11, 12] {
                let c = input_conversion(mean, inv_std, clip, input_frac).unwrap();
                let clip_q = (clip * 2f64.powi(input_frac)).round().min(32767.0) as i16;
                let span = clip / inv_std * 1.5;
                for k in -400..=400 {
                    let x = (mean + span * f64::from(k) / 400.0) as f32;
                    let want = ((f64::from(x) - mean) * inv_std * 2f64.powi(input_frac))
                        .clamp(-f64::from(clip_q), f64::from(clip_q));
                    let got = f64::from(c.convert(x, clip_q));
                    assert!(
                        (got - want).abs() <= 0.5 + 1e-9,
                        "{mean} {inv_std} {clip} at {x}: {got} vs {want}"
                    );
                }
                assert_eq!(c.convert(f32::NAN, clip_q), 0);
                assert_eq!(c.convert(f32::MAX, clip_q), clip_q);
                assert_eq!(c.convert(f32::MIN, clip_q), -clip_q);
            }
        }
    }

    #[test]
    fn without_a_normaliser_the_inputs_keep_their_precision() {
        // No normaliser: mean 0, inv_std 1, an unbounded clip; inputs at 11 bits (±16).
        let c = input_conversion(0.0, 1.0, f64::from(f32::MAX), 11).unwrap();
        for x in [0.001f32, -0.3, 1.5, 7.25, -15.9] {
            let want = (f64::from(x) * 2048.0).round();
            assert_eq!(f64::from(c.convert(x, i16::MAX)), want, "{x}");
        }
        assert_eq!(c.convert(1e30, i16::MAX), i16::MAX);
    }

    #[test]
    fn a_q15_layer_gives_up_bits_until_its_rows_fit_the_accumulator() {
        // 32 weights near 1.0: at the finest scale (2^15) a row sums to 2^20, 2^35 with inputs.
        let l = epersist_checkpoint::mlp::Dense {
            d_in: 32,
            d_out: 2,
            weight: (0..64)
                .map(|k| if k % 3 == 0 { -0.9 } else { 0.95 })
                .collect(),
            bias: vec![0.5, -0.25],
        };
        let fine = exponent_for(0.95, QFormat::Q15.max_weight());
        let (w, b) = quantize_layer(&l, fine, 12 + fine, QFormat::Q15);
        assert!(!fits_accumulator(&w, &b, 32));
        let (w, b) = quantize_layer(&l, fine - 5, 12 + fine - 5, QFormat::Q15);
        assert!(fits_accumulator(&w, &b, 32));
    }
}
