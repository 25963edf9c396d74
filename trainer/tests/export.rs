//! `epersist export`: error against the float policy on rollout states, determinism and
//! provenance of the committed reference, and refusal of bad checkpoints without writing.

use std::path::{Path, PathBuf};

use epersist_export::Checkpoint;
use epersist_export::embed::embed_source;
use epersist_export::quantize::QFormat;
use epersist_trainer::export_cmd::{ExportArgs, export, export_source};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn reference() -> PathBuf {
    root().join("firmware/policy/reference.safetensors")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("epersist-export-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn both_formats_match_the_float_policy_within_one_percent_on_rollout_states() {
    for format in [QFormat::Q15, QFormat::Q7] {
        let (_, q, r) = export_source(&reference(), format, 10).unwrap();
        assert!(r.states >= 5_000, "{}", r.states);
        assert!(
            r.max_abs_error_frac <= 0.01,
            "{format:?}: max error {} of the range",
            r.max_abs_error_frac
        );
        assert!(r.mean_abs_error_frac < r.max_abs_error_frac);
        assert_eq!(r.macs, q.macs());
        assert!(r.flash_bytes > 0 && r.ram_bytes > 0);
    }
}

#[test]
fn the_committed_reference_is_what_export_writes_and_export_is_deterministic() {
    let dir = tmp("ref");
    let out = dir.join("a.q15.rs");
    let args = ExportArgs {
        checkpoint: reference(),
        format: QFormat::Q15,
        out: Some(out.clone()),
        report: true,
        episodes: 10,
    };
    export(&args).unwrap();
    let first = std::fs::read(&out).unwrap();
    export(&args).unwrap();
    assert_eq!(
        first,
        std::fs::read(&out).unwrap(),
        "same checkpoint, different bytes"
    );
    let committed = std::fs::read(root().join("firmware/policy/reference.q15.rs")).unwrap();
    assert!(
        first == committed,
        "firmware/policy/reference.q15.rs is stale: re-export it (firmware/policy/README.md)"
    );
}

/// Exports `ck_bytes` written to a file; returns the error text, checking nothing was written.
fn refused(dir: &Path, name: &str, ck_bytes: Option<&[u8]>) -> String {
    let ck = dir.join(format!("{name}.safetensors"));
    if let Some(b) = ck_bytes {
        std::fs::write(&ck, b).unwrap();
    }
    let out = dir.join(format!("{name}.q15.rs"));
    let e = export(&ExportArgs {
        checkpoint: ck.clone(),
        format: QFormat::Q15,
        out: Some(out.clone()),
        report: false,
        episodes: 1,
    })
    .unwrap_err();
    assert!(
        !out.exists(),
        "{name}: a file was written despite the error"
    );
    let msg = format!("{e:#}");
    assert!(msg.contains(&ck.display().to_string()), "{name}: {msg}");
    msg
}

#[test]
fn bad_checkpoints_are_refused_naming_the_file_and_nothing_is_written() {
    let dir = tmp("bad");
    let good = std::fs::read(reference()).unwrap();
    refused(&dir, "missing", None);
    refused(&dir, "truncated", Some(&good[..good.len() / 2]));
    let mut ck = Checkpoint::load(&reference()).unwrap();
    let w = ck.tensors.get_mut("actor.0.weight").unwrap();
    w.shape = vec![w.shape[1], w.shape[0]];
    let e = refused(&dir, "shapes", Some(&ck.to_bytes().unwrap()));
    assert!(e.contains("actor.0.weight"), "{e}");
    let mut ck = Checkpoint::load(&reference()).unwrap();
    ck.tensors.get_mut("actor.1.bias").unwrap().data[3] = f32::NAN;
    let e = refused(&dir, "nan", Some(&ck.to_bytes().unwrap()));
    assert!(e.contains("non-finite"), "{e}");
}

#[test]
fn the_build_script_path_accepts_exports_and_checkpoints_and_refuses_the_rest() {
    let dir = tmp("embed");
    let reference_rs = root().join("firmware/policy/reference.q15.rs");
    assert!(
        embed_source(&reference_rs, None)
            .unwrap()
            .contains("pub static POLICY")
    );
    let from_ck = embed_source(&reference(), Some("q7")).unwrap();
    assert!(from_ck.contains("QWeights::Q7") && from_ck.contains("worst-case"));
    let fake = dir.join("fake.rs");
    std::fs::write(&fake, "pub static POLICY: u8 = 0;").unwrap();
    let e = embed_source(&fake, None).unwrap_err();
    assert!(
        e.contains("fake.rs") && e.contains("epersist export"),
        "{e}"
    );
    let e = embed_source(&reference(), Some("q3")).unwrap_err();
    assert!(e.contains("q3"), "{e}");
    let e = embed_source(&dir.join("none.safetensors"), None).unwrap_err();
    assert!(e.contains("none.safetensors"), "{e}");
    // A checkpoint that observes encoders cannot run on the robot.
    let mut ck = Checkpoint::load(&reference()).unwrap();
    ck.meta.config["sim"]["encoders"] = serde_json::Value::Bool(true);
    let p = dir.join("enc.safetensors");
    std::fs::write(&p, ck.to_bytes().unwrap()).unwrap();
    let e = embed_source(&p, None).unwrap_err();
    assert!(e.contains("encoders"), "{e}");
}
