//! The policy the firmware runs, embedded at build time by `build.rs` from `EPERSIST_POLICY`
//! (an exported `.rs` or a checkpoint) or the committed reference. `#![no_std]`, no heap: the
//! weights are `static` data for the core's fixed-point kernel.
#![no_std]

#[allow(missing_docs)]
mod generated {
    include!(concat!(env!("OUT_DIR"), "/policy.rs"));
}

pub use generated::{INPUT_LEN, LOOP, LOOP_WORDS, MACS, OBS_DIM, POLICY, SCRATCH_LEN};

use epersist_firmware::QPolicyRunner;
use epersist_firmware::qmlp::QError;

/// The embedded policy with its buffers, ready for the control loop.
pub type Runner = QPolicyRunner<'static, INPUT_LEN, SCRATCH_LEN>;

/// A runner for the embedded policy (checks the network once).
pub fn runner() -> Result<Runner, QError> {
    QPolicyRunner::new(&POLICY)
}

// The network reads what the loop computes (the exporter checked it; a hand-edited file fails
// here).
const _: () = assert!(
    LOOP.observation.len() == OBS_DIM,
    "the embedded policy's observation width differs from its LOOP's"
);
