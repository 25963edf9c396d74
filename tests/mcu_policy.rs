//! The foreign microcontroller crate `examples/mcu_policy`: its exported CartPole policy is what
//! `epersist export` writes for the committed checkpoint, and the fixed-point code it compiles
//! chooses as the float policy does on recorded CartPole states.

use std::path::Path;

use epersist_agent::export::rollout_states;
use epersist_checkpoint::{Checkpoint, Policy};
use epersist_env::CartPole;
use epersist_export::quantize::QFormat;
use epersist_trainer::cmd::export::export_source;

/// The exported file exactly as the microcontroller crate includes it (the test uses only some
/// of its constants).
#[allow(dead_code)]
mod mcu {
    include!("../examples/mcu_policy/src/policy.q15.rs");
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn the_committed_export_is_what_export_writes_for_the_committed_checkpoint() {
    let ck = root().join("examples/mcu_policy/cartpole.safetensors");
    let (source, _, report) = export_source(&ck, QFormat::Q15, 10).unwrap();
    let committed =
        std::fs::read_to_string(root().join("examples/mcu_policy/src/policy.q15.rs")).unwrap();
    assert!(
        source == committed,
        "examples/mcu_policy/src/policy.q15.rs is stale: re-export it (see its lib.rs)"
    );
    // No loop contract, and nothing of the robot's firmware named.
    assert!(report.loop_config.is_none());
    assert!(!source.contains("epersist_firmware") && source.contains("epersist_qmlp::q_policy!"));
}

#[test]
fn the_microcontroller_code_chooses_as_the_float_policy_on_recorded_states() {
    let ck = Checkpoint::load(&root().join("examples/mcu_policy/cartpole.safetensors")).unwrap();
    let mut float = Policy::from_checkpoint(&ck).unwrap();
    // States of 20 episodes the calibration never saw.
    let seeds: Vec<u64> = (7_000_000..7_000_020).collect();
    let states = rollout_states(&float, CartPole::new, &seeds).unwrap();
    assert!(states.len() > 5_000, "{}", states.len());
    let mut input = [0i16; mcu::INPUT_LEN];
    let mut scratch = [0i16; mcu::SCRATCH_LEN];
    let mut want = [0.0f32];
    let same = states
        .iter()
        .filter(|s| {
            float.act(s, &mut want);
            mcu::POLICY.act(s, &mut input, &mut scratch).unwrap() == want[0]
        })
        .count();
    let agreement = same as f64 / states.len() as f64;
    assert!(agreement >= 0.999, "{same} of {} states", states.len());
}
