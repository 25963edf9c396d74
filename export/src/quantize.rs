//! Checkpoint → fixed-point policy → Rust source for the firmware.
//!
//! Choices (see also `epersist_firmware::qmlp`):
//! - **Power-of-two scales per tensor**: requantisation is a rounding shift, no multiplier.
//! - **The normaliser is folded into the input conversion**, not into the first layer's weights:
//!   `(obs − mean)·inv_std` is linear, so folding it into W₁ would be exact, but the per-input
//!   scales differ by 15× or more (pitch in radians against rate in rad/s), and one weight
//!   exponent for the folded W₁ would leave the small rows with 3–4 fewer bits in q7. Converting
//!   each observation once (one multiply) keeps every input at one scale and the clip exact.
//! - **Input format**: from the largest normalised value seen on the calibration (rollout)
//!   states with a 25 % margin, or ±clip without calibration; values beyond saturate.
//! - **Weights**: the largest exponent at which the layer's largest |w| fits `i8`/`i16`.
//! - **Biases**: `i32` at the accumulator's exponent, lowered only if a bias would not fit.
//! - **tanh layers** output Q15 (|tanh| < 1). **ReLU and the output layer** take their
//!   exponent from the calibration states' activations with a 25 % margin (without calibration:
//!   interval bounds from the input range, never saturating).

use std::fmt::Write as _;

use epersist_firmware::LoopConfig;
use epersist_firmware::qmlp::{QActivation, QLayer, QMlp, QPolicy, QWeights};

use epersist_checkpoint::checkpoint::{ActionSpec, Checkpoint};
use epersist_checkpoint::mlp::{Activation, MlpScratch};
use epersist_checkpoint::policy::Policy;

/// Weight precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QFormat {
    /// 8-bit weights, 32-bit accumulators.
    Q7,
    /// 16-bit weights, 64-bit accumulators.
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
    /// Weights `[d_out][d_in]`, in the format's range.
    pub weights: Vec<i16>,
    /// Biases.
    pub bias: Vec<i32>,
    /// Fractional bits of the biases.
    pub bias_frac: u8,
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
    /// Action bounds.
    pub action_low: f32,
    /// Action bounds.
    pub action_high: f32,
}

/// Why a checkpoint cannot be quantised.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QuantizeError {
    /// Only single continuous-action policies run on the robot.
    #[error("the policy must have one continuous action (a Box of 1); this one has {0}")]
    Action(String),
    /// A weight or calibration value is not finite.
    #[error("{0} is not finite")]
    NonFinite(String),
    /// A layer is too wide for the kernel's accumulator bound.
    #[error("layer {layer} has {d_in} inputs; the q7 kernel's i32 accumulator allows at most 512")]
    TooWide {
        /// The layer.
        layer: usize,
        /// Its input width.
        d_in: usize,
    },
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
    let policy = Policy::from_checkpoint(ck)?;
    let (low, high) = match &ck.meta.env.action {
        ActionSpec::Box { low, high } if low.len() == 1 => (low[0], high[0]),
        other => return Err(QuantizeError::Action(format!("{other:?}"))),
    };
    let actor = policy.actor().clone();
    let d_obs = actor.d_in();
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
        if format == QFormat::Q7 && l.d_in > 512 {
            return Err(QuantizeError::TooWide {
                layer: k,
                d_in: l.d_in,
            });
        }
        if let Some(i) = l.weight.iter().chain(&l.bias).position(|v| !v.is_finite()) {
            return Err(QuantizeError::NonFinite(format!("layer {k} parameter {i}")));
        }
        let w_max = l
            .weight
            .iter()
            .fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        let w_frac = exponent_for(w_max, format.max_weight()).clamp(-8, 30);
        let acc_frac = (frac_in + w_frac).clamp(0, 62);
        let b_max = l.bias.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        let bias_frac = acc_frac
            .min(exponent_for(b_max, f64::from(i32::MAX) / 2.0))
            .max(0);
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
        let ws = 2f64.powi(w_frac);
        let mut weights = Vec::with_capacity(l.d_in * l.d_out);
        for o in 0..l.d_out {
            for i in 0..l.d_in {
                let q = (f64::from(l.weight[i * l.d_out + o]) * ws).round();
                weights.push(q.clamp(-format.max_weight(), format.max_weight()) as i16);
            }
        }
        let bs = 2f64.powi(bias_frac);
        let bias = l
            .bias
            .iter()
            .map(|b| {
                (f64::from(*b) * bs)
                    .round()
                    .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
            })
            .collect();
        layers.push(QLayerData {
            d_in: l.d_in,
            d_out: l.d_out,
            weights,
            bias,
            bias_frac: bias_frac as u8,
            acc_frac: acc_frac as u8,
            activation,
        });
        frac_in = i32::from(activation.out_frac());
    }
    Ok(Quantized {
        format,
        layers,
        input_frac: input_frac as u8,
        obs_mean: mean,
        obs_inv_std: inv_std,
        obs_clip: clip,
        action_low: low,
        action_high: high,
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
                bias_frac: l.bias_frac,
                acc_frac: l.acc_frac,
                activation: l.activation,
            })
            .collect();
        let p = QPolicy {
            mlp: QMlp {
                layers: &layers,
                input_frac: self.input_frac,
            },
            obs_mean: &self.obs_mean,
            obs_inv_std: &self.obs_inv_std,
            obs_clip: self.obs_clip,
            action_low: self.action_low,
            action_high: self.action_high,
        };
        f(&p)
    }

    /// Multiply-accumulates per inference.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.d_in * l.d_out).sum()
    }

    /// Flash bytes of the policy data: weights, biases, normaliser and the tanh table.
    pub fn flash_bytes(&self) -> usize {
        let w: usize =
            self.layers.iter().map(|l| l.weights.len()).sum::<usize>() * self.format.weight_bytes();
        let b: usize = self.layers.iter().map(|l| l.bias.len() * 4).sum();
        let norm = self.obs_mean.len() * 8;
        w + b + norm + 257 * 2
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
    /// for `include!` in the firmware; `source` names where it came from (e.g. a content hash) and
    /// `extra` are further lines of items (e.g. the control period the policy was trained at).
    pub fn to_rust(&self, source: &str, extra: &[String]) -> String {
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
        let _ = writeln!(
            s,
            "\nstatic OBS_MEAN: [f32; {}] = [{}];",
            self.obs_mean.len(),
            floats(&self.obs_mean)
        );
        let _ = writeln!(
            s,
            "static OBS_INV_STD: [f32; {}] = [{}];",
            self.obs_inv_std.len(),
            floats(&self.obs_inv_std)
        );
        // Data only: the kernel's types live in the firmware's `q_policy!`.
        let _ = writeln!(s, "\nepersist_firmware::q_policy! {{");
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
                "        ({}, {}, W{k}, B{k}, {}, {}, {act}),",
                l.d_in, l.d_out, l.bias_frac, l.acc_frac
            );
        }
        let _ = writeln!(s, "    ],");
        let _ = writeln!(s, "    obs_mean: OBS_MEAN,");
        let _ = writeln!(s, "    obs_inv_std: OBS_INV_STD,");
        let _ = writeln!(s, "    obs_clip: {:?},", self.obs_clip);
        let _ = writeln!(
            s,
            "    action: ({:?}, {:?}),",
            self.action_low, self.action_high
        );
        let _ = writeln!(s, "}}");
        s
    }
}

/// FNV-1a 64-bit hash, to name a checkpoint's content in generated code (not for security).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Errors of the quantised policy against the float one on `states`, as fractions of the action
/// range: `(max, mean)`.
pub fn action_errors(q: &Quantized, float: &Policy, states: &[Vec<f32>]) -> (f64, f64) {
    let range = f64::from(q.action_high - q.action_low).max(f64::MIN_POSITIVE);
    let mut float = float.clone();
    let mut a = [0.0f32; 1];
    let (mut max, mut sum) = (0.0f64, 0.0f64);
    q.with_policy(|p| {
        let mut input = vec![0i16; p.obs_dim()];
        let mut scratch = vec![0i16; 2 * p.mlp.max_width()];
        for s in states {
            float.act(s, &mut a);
            let qa = p.act(s, &mut input, &mut scratch).unwrap_or(f32::NAN);
            let e = (f64::from(qa) - f64::from(a[0])).abs() / range;
            let e = if e.is_finite() { e } else { 1.0 };
            max = max.max(e);
            sum += e;
        }
    });
    (max, sum / states.len().max(1) as f64)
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
/// are spelled out in a comment above them).
pub fn firmware_source(
    q: &Quantized,
    contract: &LoopConfig,
    content_hash: u64,
    calibration: &str,
) -> String {
    let mut extra = vec![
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
        &format!("checkpoint with FNV-1a-64 {content_hash:016x}; ranges from {calibration}"),
        &extra,
    )
}
