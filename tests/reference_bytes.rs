//! Training is reproducible byte for byte: the default `train` writes the committed reference
//! policy exactly, and CartPole seed 6 (the slowest of the learner's benchmark seeds) writes a
//! `best` checkpoint with the committed SHA-256. Any change to the environment, the learner, the
//! loop or the checkpoint writer that alters a single bit of training shows here first; a change
//! that alters the bytes on purpose (a new checkpoint format) keeps the tensors bit-identical and
//! pins the new bytes again.

use std::path::{Path, PathBuf};

use epersist_checkpoint::digest::sha256_hex;
use epersist_config::train::{EnvName, resolve};
use epersist_recipe::training::{RunOptions, train};
use epersist_trainer::cmd::train::DEFAULT_ENV;

/// SHA-256 of `epersist train --env cartpole --seed 6 --target-return 475`'s `best.safetensors`
/// (`sha256sum` prints the same). Re-pinned when the defaults' `sim.commands.max_turn` became a
/// yaw rate (0.4 rad/s): with `--set sim.commands.max_turn=0.1` the run still writes the bytes
/// pinned before, `7f6264cc…7581`, so only the recorded configuration changed.
const CARTPOLE_SEED6_BEST_SHA256: &str =
    "d7b8d19b29739a0e4ce648cce186f74be1154295ab8dcbd0ddc62cadb5e7f9a0";

fn run_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("epersist-bytes-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn options(dir: &Path) -> RunOptions {
    RunOptions {
        out: Some(dir.to_path_buf()),
        quiet: true,
        resume: false,
    }
}

#[test]
fn the_default_training_writes_the_committed_reference_policy_byte_for_byte() {
    let dir = run_dir("default");
    // What `cargo run --release -- train` resolves: no file, no flag.
    let cfg = resolve(None, &[], None, DEFAULT_ENV).unwrap();
    train(&cfg, &options(&dir)).unwrap();
    let written = std::fs::read(dir.join("best.safetensors")).unwrap();
    let reference = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware/policy/reference.safetensors"),
    )
    .unwrap();
    assert!(
        written == reference,
        "the default training's best.safetensors ({} bytes, sha256 {}) differs from firmware/policy/reference.safetensors ({} bytes, sha256 {})",
        written.len(),
        sha256_hex(&written),
        reference.len(),
        sha256_hex(&reference)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cartpole_seed_6_writes_the_committed_best_checkpoint() {
    let dir = run_dir("cartpole6");
    let sets = ["seed=6".to_string(), "target_return=475.0".to_string()];
    let cfg = resolve(None, &sets, Some(EnvName::Cartpole), DEFAULT_ENV).unwrap();
    let summary = train(&cfg, &options(&dir)).unwrap();
    assert!(summary.target_reached, "{summary:?}");
    let best = std::fs::read(dir.join("best.safetensors")).unwrap();
    assert_eq!(sha256_hex(&best), CARTPOLE_SEED6_BEST_SHA256);
    let _ = std::fs::remove_dir_all(&dir);
}
