//! Which policy the simulated robot's firmware runs, and the simulation it was trained in.

use std::path::Path;

use anyhow::{Context, bail};
use epersist_checkpoint::Checkpoint;
use epersist_env::RobotEnvConfig;
use epersist_export::quantize::{QFormat, Quantized, loop_of, quantize};
use epersist_firmware::{LoopConfig, PolicyFn};
use epersist_trainer::config::{TrainConfig, apply_sets};

/// The committed reference checkpoint, whose export the firmware embeds: its training
/// configuration is the simulation `serve` runs by default.
const REFERENCE: &[u8] = include_bytes!("../../firmware/policy/reference.safetensors");

/// The fixed-point policy the simulated firmware runs.
pub enum ServePolicy {
    /// The policy embedded in the firmware build (`epersist-policy`).
    Embedded(epersist_policy::Runner),
    /// A checkpoint quantised at start-up (q15, worst-case ranges, as the build script does).
    Checkpoint(Box<OwnedPolicy>),
}

/// A quantised policy with its buffers.
pub struct OwnedPolicy {
    q: Quantized,
    input: Vec<i16>,
    scratch: Vec<i16>,
}

impl PolicyFn for ServePolicy {
    fn act(&mut self, obs: &[f32]) -> Option<f32> {
        match self {
            Self::Embedded(r) => r.act(obs),
            Self::Checkpoint(p) => {
                let OwnedPolicy { q, input, scratch } = &mut **p;
                q.with_policy(|p| p.act(obs, input, scratch).ok())
            }
        }
    }
}

/// What `serve` runs: the policy, the simulated robot and the loop contract its chip was made
/// for (the nominal robot's, also when `--set` changes the simulated one).
pub struct Setup {
    /// The policy.
    pub policy: ServePolicy,
    /// The simulated robot.
    pub sim: RobotEnvConfig,
    /// The firmware's loop contract.
    pub contract: LoopConfig,
    /// What runs, in words, for the start-up line.
    pub description: String,
}

/// The setup for `--policy` (a checkpoint; none: the embedded reference) with `sets`
/// (`sim.robot.`, `sim.imu.`, `sim.latency_ticks` keys) applied to the simulated robot.
pub fn setup(policy: Option<&Path>, sets: &[String]) -> anyhow::Result<Setup> {
    let (ck, name) = match policy {
        None => (
            Checkpoint::from_bytes(REFERENCE, Path::new("reference.safetensors"))
                .context("the embedded reference checkpoint")?,
            "the embedded reference policy".to_string(),
        ),
        Some(p) if p.extension().is_some_and(|e| e == "rs") => bail!(
            "{}: an exported source is compiled into the firmware, not read at run time: build with `EPERSIST_POLICY={} cargo build --release -p epersist-serve` and run without --policy, or pass the checkpoint it came from",
            p.display(),
            p.display()
        ),
        Some(p) => (
            Checkpoint::load(p).with_context(|| format!("--policy {}", p.display()))?,
            p.display().to_string(),
        ),
    };
    let path = policy.unwrap_or(Path::new("reference.safetensors"));
    let cfg = TrainConfig::of_checkpoint(&ck, path)?;
    // The embedded policy runs the contract it was exported with (its `LOOP`).
    let contract = match policy {
        None => epersist_policy::LOOP,
        Some(_) => loop_of(&ck).with_context(|| format!("{}", path.display()))?,
    };
    let changed = apply_sets(&cfg, sets, &["sim.robot.", "sim.imu.", "sim.latency_ticks"])?;
    let policy = match policy {
        None => ServePolicy::Embedded(
            epersist_policy::runner().map_err(|e| anyhow::anyhow!("the embedded policy: {e:?}"))?,
        ),
        Some(_) => {
            let q = quantize(&ck, QFormat::Q15, None)
                .with_context(|| format!("quantising {}", path.display()))?;
            let width = q.max_width();
            ServePolicy::Checkpoint(Box::new(OwnedPolicy {
                input: vec![0; q.inputs.len()],
                scratch: vec![0; 2 * width],
                q,
            }))
        }
    };
    Ok(Setup {
        policy,
        sim: changed.sim,
        contract,
        description: name,
    })
}
