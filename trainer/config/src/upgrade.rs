//! Reading checkpoints of every supported format version: version 1 files carry the resolved
//! training configuration, from which their loop contract is derived exactly as training derives
//! it today ([`epersist_robot::loop_config()`]); version 2 files keep their A2C configuration in
//! the resume state. Both load as the current version in memory, and `epersist upgrade`
//! rewrites them (with the integrity hash).

use std::path::Path;

use anyhow::{Context, bail};
use epersist_checkpoint::{Checkpoint, FORMAT_VERSION, LearnerSpec};
use epersist_firmware::mpu6050::Dlpf;
use serde_json::Value;

use crate::a2c::{A2cConfig, LEARNER_KIND};
use crate::train::{EnvName, TrainConfig};

/// Reads and checks `path`, converting an older format to the current one in memory.
pub fn load(path: &Path) -> anyhow::Result<Checkpoint> {
    let ck = Checkpoint::load(path)?;
    upgrade(ck).with_context(|| {
        format!(
            "{}: converting it to format version {FORMAT_VERSION}",
            path.display()
        )
    })
}

/// `ck` in the current format: unchanged if it is already, otherwise converted one version at a
/// time: version 1's configuration migrated and its loop contract derived; version 2's A2C
/// configuration moved from the resume state into `learner`, its planned budget taken from its
/// training configuration. Tensors, counters and the rest of the resume state are kept as they
/// are; saving the result writes the integrity hash.
pub fn upgrade(mut ck: Checkpoint) -> anyhow::Result<Checkpoint> {
    let robot = ![EnvName::Cartpole, EnvName::Pendulum]
        .iter()
        .any(|e| ck.meta.env.name == e.as_str());
    if robot {
        default_old_observation(&mut ck.meta.config);
    }
    if ck.meta.format_version == 1 {
        migrate_v1_config(&mut ck.meta.config)?;
        if robot {
            let cfg: TrainConfig = serde_json::from_value(ck.meta.config.clone())
                .context("its training configuration does not parse")?;
            let gains = epersist_firmware::defaults::SHIPPED_GAINS;
            ck.meta.loop_config = Some(epersist_robot::loop_config(&cfg.sim, gains)?);
        }
        ck.meta.format_version = 2;
    }
    if ck.meta.format_version == 2 {
        let config = ck
            .meta
            .state
            .get_mut("agent")
            .and_then(Value::as_object_mut)
            .and_then(|agent| agent.remove("config"))
            .or_else(|| ck.meta.config.get("agent").cloned())
            .context("it records no A2C configuration (state.agent.config or config.agent)")?;
        // Both configurations as this version writes them, settings added since at their
        // defaults (which are what the run trained with).
        let config: A2cConfig =
            serde_json::from_value(config).context("its A2C configuration does not parse")?;
        ck.meta.learner = Some(LearnerSpec {
            kind: LEARNER_KIND.into(),
            config: serde_json::to_value(config)?,
        });
        if let Ok(cfg) = serde_json::from_value::<TrainConfig>(ck.meta.config.clone()) {
            ck.meta.config = serde_json::to_value(cfg)?;
        }
        ck.meta.planned_steps = Some(
            ck.meta
                .config
                .get("steps")
                .and_then(Value::as_u64)
                .unwrap_or(ck.meta.steps),
        );
        ck.meta.format_version = 3;
    }
    debug_assert_eq!(ck.meta.format_version, FORMAT_VERSION);
    Ok(ck)
}

/// A robot configuration written before `sim.observation` existed trained on
/// `[pitch, pitch_rate]` and its past actions (what its `loop` records); today's default
/// observes more, so the key is filled in with what it meant then.
fn default_old_observation(config: &mut Value) {
    if let Some(sim) = config.get_mut("sim").and_then(Value::as_object_mut)
        && !sim.contains_key("observation")
        && let Ok(old) = serde_json::to_value(epersist_robot::PITCH_OBSERVATION)
    {
        sim.insert("observation".into(), old);
    }
}

/// Version 1 described the MPU6050's low-pass filter as one bandwidth, `sim.imu.dlpf_hz`
/// (the accelerometer's); version 2 names the chip's `DLPF_CFG` setting, `sim.dlpf`, whose
/// accelerometer bandwidth that was.
fn migrate_v1_config(config: &mut Value) -> anyhow::Result<()> {
    let Some(imu) = config
        .pointer_mut("/sim/imu")
        .and_then(Value::as_object_mut)
    else {
        return Ok(());
    };
    let Some(hz) = imu.remove("dlpf_hz") else {
        return Ok(());
    };
    let hz = hz.as_f64().unwrap_or(f64::NAN) as f32;
    let Some(dlpf) = Dlpf::ALL.into_iter().find(|d| d.accel_hz() == hz) else {
        bail!(
            "`sim.imu.dlpf_hz` = {hz} is no MPU6050 DLPF setting (accelerometer bandwidths 260, 184, 94, 44, 21, 10, 5 Hz)"
        );
    };
    if let Some(sim) = config.get_mut("sim").and_then(Value::as_object_mut) {
        sim.insert("dlpf".into(), serde_json::to_value(dlpf)?);
    }
    Ok(())
}
