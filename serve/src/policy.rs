//! Which policy the simulated robot's firmware runs, and the simulation it was trained in.

use std::path::Path;

use anyhow::{Context, bail};
use epersist_checkpoint::Checkpoint;
use epersist_config::train::{TrainConfig, apply_sets};
use epersist_export::quantize::{QFormat, Quantized, loop_of, quantize};
use epersist_firmware::{LoopConfig, PolicyFn};
use epersist_robot::RobotEnvConfig;

/// The committed reference checkpoint, whose export the firmware embeds: its training
/// configuration is the simulation `serve` runs by default.
const REFERENCE: &[u8] = include_bytes!("../../firmware/policy/reference.safetensors");

/// The fixed-point policy the simulated firmware runs.
pub enum ServePolicy {
    /// The policy embedded in the firmware build (`epersist-policy`).
    Embedded(epersist_policy::Runner),
    /// A checkpoint quantised at start-up (q15, worst-case ranges, as the build script does),
    /// or an exported source read back.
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

/// `cfg` with `sets` applied to the simulated robot; refuses a noise-free IMU, which the
/// firmware would rightly take for a stuck one (20 identical samples) and never arm.
fn robot_sets(cfg: &TrainConfig, sets: &[String]) -> anyhow::Result<TrainConfig> {
    let changed = apply_sets(cfg, sets, &["sim.robot.", "sim.imu.", "sim.latency_ticks"])?;
    if !changed.sim.imu.noise {
        bail!(
            "sim.imu.noise=false: a noise-free IMU repeats its sample while the robot is held still, which the firmware takes for a stuck sensor (20 identical samples), so it would never arm"
        );
    }
    Ok(changed)
}

/// `q` with its buffers.
fn owned(q: Quantized) -> ServePolicy {
    let width = q.max_width();
    ServePolicy::Checkpoint(Box::new(OwnedPolicy {
        input: vec![0; q.inputs.len()],
        scratch: vec![0; 2 * width],
        q,
    }))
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

/// The reference checkpoint and its training configuration.
fn reference() -> anyhow::Result<(Checkpoint, TrainConfig)> {
    let path = Path::new("reference.safetensors");
    let ck =
        Checkpoint::from_bytes(REFERENCE, path).context("the embedded reference checkpoint")?;
    let cfg = TrainConfig::of_checkpoint(&ck, path)?;
    Ok((ck, cfg))
}

/// The setup for `--policy` (a checkpoint, or a source `epersist export` wrote; none: the
/// embedded reference) with `sets` (`sim.robot.`, `sim.imu.`, `sim.latency_ticks` keys) applied
/// to the simulated robot. An exported source runs in the reference's simulation (it carries
/// its loop contract, not its training configuration); one whose contract ticks at another
/// rate or observes something else is refused when the simulation is built.
pub fn setup(policy: Option<&Path>, sets: &[String]) -> anyhow::Result<Setup> {
    let (policy, cfg, contract, description) = match policy {
        // The embedded policy runs the contract it was exported with (its `LOOP`).
        None => (
            ServePolicy::Embedded(
                epersist_policy::runner()
                    .map_err(|e| anyhow::anyhow!("the embedded policy: {e:?}"))?,
            ),
            reference()?.1,
            epersist_policy::LOOP,
            "the embedded reference policy".to_string(),
        ),
        Some(p) if p.extension().is_some_and(|e| e == "rs") => {
            // Bounded and regular: a FIFO, a device or a huge file named `.rs` is refused
            // before anything is read.
            let bytes =
                epersist_checkpoint::atomic::read_bounded(p, epersist_checkpoint::atomic::MAX_READ)
                    .with_context(|| format!("--policy {}", p.display()))?;
            let text = String::from_utf8(bytes)
                .map_err(|_| anyhow::anyhow!("--policy {}: not UTF-8 text", p.display()))?;
            if !text.starts_with(epersist_export::embed::MARKER) {
                bail!(
                    "{}: not a file written by `epersist export` (its first line is not the @generated marker)",
                    p.display()
                );
            }
            // An export runs only with its passed gate recorded (and covered by its hash).
            epersist_export::quantize::check_source(&text)
                .with_context(|| format!("{}", p.display()))?;
            epersist_export::quantize::check_record(&text)
                .map_err(|e| anyhow::anyhow!("--policy {}: {e}", p.display()))?;
            let contract = epersist_export::embed::loop_from_source(&text)
                .with_context(|| format!("{}", p.display()))?;
            let q = epersist_export::embed::quantized_from_source(&text)
                .with_context(|| format!("{}", p.display()))?;
            (owned(q), reference()?.1, contract, p.display().to_string())
        }
        Some(p) => {
            // The checkpoint's error names the file already.
            let ck = Checkpoint::load(p).context("--policy")?;
            let cfg = TrainConfig::of_checkpoint(&ck, p)?;
            let contract = loop_of(&ck).with_context(|| format!("{}", p.display()))?;
            let q = quantize(&ck, QFormat::Q15, None)
                .with_context(|| format!("quantising {}", p.display()))?;
            gate(&ck, &q, &cfg, contract, p)?;
            (owned(q), cfg, contract, p.display().to_string())
        }
    };
    Ok(Setup {
        policy,
        sim: robot_sets(&cfg, sets)?.sim,
        contract,
        description,
    })
}

/// Rollout episodes the fixed-point policy is checked on before it runs (seeds from
/// [`GATE_SEED_OFFSET`]).
pub const GATE_EPISODES: u32 = 4;
/// The gate's first rollout seed (apart from training's and export's seeds).
pub const GATE_SEED_OFFSET: u64 = 5_000_000;

/// The export gate on the simulated board: the q15 policy `q` must act as the float policy in
/// `ck` to within 1 % of the action range on rollouts of the float policy in the robot it was
/// trained for, or it does not run (as `epersist export` would not write it).
fn gate(
    ck: &Checkpoint,
    q: &Quantized,
    cfg: &TrainConfig,
    contract: LoopConfig,
    path: &Path,
) -> anyhow::Result<()> {
    let float = epersist_checkpoint::Policy::from_checkpoint(ck)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut sim = cfg.sim.clone();
    // Rollouts of the nominal robot (no randomisation, as the export's).
    sim.randomize.enabled = false;
    // Checked here, so the maker below cannot fail.
    epersist_robot::TwsbrEnv::with_loop(sim.clone(), contract)
        .with_context(|| format!("{}: its robot", path.display()))?;
    let make = || {
        epersist_robot::TwsbrEnv::with_loop(sim.clone(), contract)
            .unwrap_or_else(|e| unreachable!("checked above: {e}"))
    };
    let seeds: Vec<u64> = (0..u64::from(GATE_EPISODES))
        .map(|k| GATE_SEED_OFFSET + k)
        .collect();
    let states = epersist_rollout::export::rollout_states(&float, make, &seeds)
        .with_context(|| format!("{}: rollouts for the export gate", path.display()))?;
    let check = epersist_export::check::ExportCheck::measure(q, &float, &states);
    if let Some(why) = check.failure(QFormat::Q15) {
        bail!(
            "--policy {}: {why}; the simulated board runs only a policy that passes the export gate (`epersist export` refuses it too)",
            path.display()
        );
    }
    Ok(())
}
