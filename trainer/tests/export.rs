//! `epersist export`: error against the float policy on rollout states, determinism and
//! provenance of the committed reference, and refusal of bad checkpoints without writing.

use std::path::Path;

use epersist_checkpoint::Checkpoint;
use epersist_export::embed::embed_source;
use epersist_export::quantize::QFormat;
use epersist_trainer::cmd::export::{ExportArgs, export, export_source};

mod common;
use common::{Scratch, reference, root};

/// This test's scratch directory: an empty directory, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::new("export", name)
}

#[test]
fn both_formats_match_the_float_policy_within_one_percent_on_rollout_states() {
    for format in [QFormat::Q15, QFormat::Q7] {
        // 15 episodes: on the training robots, pushed up to 0.25 N·s, the reference's episodes
        // last 3.6 s on average, and the check needs its 5,000 states.
        let (_, q, r) = export_source(&reference(), format, 15).unwrap();
        assert!(r.check.states >= 5_000, "{}", r.check.states);
        assert!(
            r.check.max_abs_error_frac <= 0.01,
            "{format:?}: max error {} of the range",
            r.check.max_abs_error_frac
        );
        assert!(r.check.mean_abs_error_frac < r.check.max_abs_error_frac);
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
fn the_build_script_path_embeds_checked_exports_only_and_refuses_the_rest() {
    let dir = tmp("embed");
    let reference_rs = root().join("firmware/policy/reference.q15.rs");
    let text = std::fs::read_to_string(&reference_rs).unwrap();
    assert!(
        embed_source(&reference_rs)
            .unwrap()
            .contains("epersist_firmware::q_policy!")
    );
    assert!(
        text.contains("// Export check: passed"),
        "the reference records its check"
    );
    // Data only: no field of the kernel's types is spelled out in an exported file.
    assert!(!text.contains("qmlp::") && !text.contains("bias_frac:"));
    let fake = dir.join("fake.rs");
    std::fs::write(&fake, "pub static POLICY: u8 = 0;").unwrap();
    let e = embed_source(&fake).unwrap_err().to_string();
    assert!(
        e.contains("fake.rs") && e.contains("epersist export"),
        "{e}"
    );
    // A checkpoint, of any version, is refused with the command that exports it: its
    // fixed-point error is not known.
    let e = embed_source(&reference()).unwrap_err().to_string();
    assert!(
        e.contains("reference.safetensors")
            && e.contains("epersist export")
            && e.contains("not embedded"),
        "{e}"
    );
    let p = dir.join("v1.safetensors");
    std::fs::write(
        &p,
        as_version_1(&Checkpoint::load(&reference()).unwrap())
            .to_bytes()
            .unwrap(),
    )
    .unwrap();
    let e = embed_source(&p).unwrap_err().to_string();
    assert!(
        e.contains("v1.safetensors") && e.contains("epersist export"),
        "{e}"
    );
    let e = embed_source(&dir.join("none.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.safetensors"), "{e}");
    // An export without its check record (an older epersist's, re-hashed) is refused.
    let unrecorded: String = text
        .lines()
        .filter(|l| !l.starts_with("// Export check: "))
        .map(|l| format!("{l}\n"))
        .collect();
    let old = dir.join("old.q15.rs");
    std::fs::write(&old, rehash(&unrecorded)).unwrap();
    let e = embed_source(&old).unwrap_err().to_string();
    assert!(
        e.contains("old.q15.rs") && e.contains("records no export check"),
        "{e}"
    );
    // An exported file whose loop contract was edited fails the build, naming it: by its
    // content hash, and (re-hashed, as a tool might) by the contract's own check.
    let bad = dir.join("bad.q15.rs");
    // The first word is the contract's magic and version (`0x4c43000N`).
    let edited = text.replacen("0x4c43000", "0x4c43010", 1);
    assert_ne!(edited, text);
    std::fs::write(&bad, &edited).unwrap();
    let e = embed_source(&bad).unwrap_err().to_string();
    assert!(
        e.contains("bad.q15.rs") && e.contains("does not match its hash"),
        "{e}"
    );
    std::fs::write(&bad, rehash(&edited)).unwrap();
    let e = embed_source(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.q15.rs") && e.contains("LOOP_WORDS"), "{e}");
}

/// `text` (an exported source) with its content hash recomputed.
fn rehash(text: &str) -> String {
    let prefix = epersist_export::quantize::CONTENT_HASH_PREFIX;
    let at = text.find(prefix).unwrap();
    let end = at + text[at..].find('\n').unwrap();
    let body = &text[end + 1..];
    format!(
        "{}{prefix}{}\n{body}",
        &text[..at],
        epersist_checkpoint::digest::sha256_hex(body.as_bytes())
    )
}

/// `ck` as format version 2 wrote it: the A2C configuration in the resume state, no learner,
/// no planned budget, no integrity hash.
fn as_version_2(ck: &Checkpoint) -> Checkpoint {
    let mut v2 = ck.clone();
    v2.meta.format_version = 2;
    let learner = v2.meta.learner.take().unwrap();
    v2.meta.planned_steps = None;
    v2.meta.state["agent"]["config"] = learner.config;
    v2
}

/// `ck` as format version 1 wrote it: no typed loop, the DLPF as `sim.imu.dlpf_hz`.
fn as_version_1(ck: &Checkpoint) -> Checkpoint {
    let mut v1 = as_version_2(ck);
    v1.meta.format_version = 1;
    v1.meta.loop_config = None;
    let sim = v1.meta.config["sim"].as_object_mut().unwrap();
    assert_eq!(sim.remove("dlpf"), Some(serde_json::json!("hz42")));
    sim["imu"]["dlpf_hz"] = serde_json::json!(44.0);
    v1
}

#[test]
fn a_version_2_checkpoint_upgrades_to_the_committed_reference_byte_for_byte() {
    // The reference before the reversal band, as the last format 2 release wrote it, and as
    // format 3 keeps it (the same tensors).
    let fixture = root().join("tests/fixtures/reference_v2.safetensors");
    let before_band = root().join("tests/fixtures/reference_v3_before_band.safetensors");
    let reference_bytes = std::fs::read(&before_band).unwrap();
    let v3 = Checkpoint::load(&before_band).unwrap();
    assert_eq!(v3.meta.format_version, 3);
    let dir = tmp("upgrade2");
    let p = dir.join("old.safetensors");
    std::fs::copy(&fixture, &p).unwrap();
    let v2 = Checkpoint::load(&p).unwrap();
    assert_eq!(v2.meta.format_version, 2);
    assert_eq!(v2.tensors, v3.tensors);
    assert_eq!(epersist_config::upgrade::load(&p).unwrap(), v3);
    epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&p)).unwrap();
    assert!(std::fs::read(&p).unwrap() == reference_bytes);
    // The synthetic format 2 layout the other tests start from converts alike, for the
    // reference of today too.
    std::fs::write(&p, as_version_2(&v3).to_bytes().unwrap()).unwrap();
    epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&p)).unwrap();
    assert!(std::fs::read(&p).unwrap() == reference_bytes);
    let today = Checkpoint::load(&reference()).unwrap();
    std::fs::write(&p, as_version_2(&today).to_bytes().unwrap()).unwrap();
    epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&p)).unwrap();
    assert!(std::fs::read(&p).unwrap() == std::fs::read(reference()).unwrap());
}

#[test]
fn a_version_1_checkpoint_converts_exactly_to_the_committed_reference() {
    let v3 = Checkpoint::load(&reference()).unwrap();
    assert_eq!(v3.meta.format_version, 3);
    let v1 = as_version_1(&v3);
    let dir = tmp("upgrade");
    let p = dir.join("old.safetensors");
    std::fs::write(&p, v1.to_bytes().unwrap()).unwrap();
    assert_eq!(Checkpoint::load(&p).unwrap().meta.format_version, 1);
    // In memory, on every load path.
    assert_eq!(epersist_config::upgrade::load(&p).unwrap(), v3);
    // On disk: rewritten in place, then left alone.
    epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&p)).unwrap();
    assert_eq!(Checkpoint::load(&p).unwrap(), v3);
    let once = std::fs::read(&p).unwrap();
    epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&p)).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), once);
    // A DLPF bandwidth no MPU6050 setting has is refused, naming the key; the file is kept.
    let mut odd = v1.clone();
    odd.meta.config["sim"]["imu"]["dlpf_hz"] = serde_json::json!(50.0);
    let q = dir.join("odd.safetensors");
    let bytes = odd.to_bytes().unwrap();
    std::fs::write(&q, &bytes).unwrap();
    let e = format!(
        "{:#}",
        epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&q)).unwrap_err()
    );
    assert!(
        e.contains("sim.imu.dlpf_hz") && e.contains("odd.safetensors"),
        "{e}"
    );
    assert_eq!(std::fs::read(&q).unwrap(), bytes);
}

#[test]
fn the_report_shows_the_loop_the_chip_will_run() {
    let dir = tmp("loop");
    let args = ExportArgs {
        checkpoint: reference(),
        format: QFormat::Q15,
        out: Some(dir.join("p.rs")),
        report: true,
        episodes: 2,
    };
    let r = export(&args).unwrap();
    let json = serde_json::to_value(&r).unwrap();
    let l = &json["loop"];
    assert_eq!(l["decision_ticks"], 2);
    assert_eq!(l["actuation"]["drive_mode"], "brake");
    assert_eq!(l["sensing"]["dlpf"], "hz42");
    assert_eq!(l["observation"][0], "pitch");
    let source = std::fs::read_to_string(dir.join("p.rs")).unwrap();
    assert_eq!(
        epersist_export::embed::loop_from_source(&source).unwrap(),
        Checkpoint::load(&reference())
            .unwrap()
            .meta
            .loop_config
            .unwrap()
    );
}

#[test]
fn probe_upgrade_through_a_symbolic_link_converts_the_file_it_names() {
    let dir = tmp("link");
    let target = dir.join("old.safetensors");
    let v1 = as_version_1(&Checkpoint::load(&reference()).unwrap());
    std::fs::write(&target, v1.to_bytes().unwrap()).unwrap();
    let link = dir.join("link.safetensors");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    epersist_trainer::cmd::upgrade::upgrade_files(std::slice::from_ref(&link)).unwrap();
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert_eq!(Checkpoint::load(&target).unwrap().meta.format_version, 3);
}

/// A configuration written before `sim.observation` existed meant `[pitch, pitch_rate]`: that
/// is what loading fills in (its `loop` says so too), not today's default.
#[test]
fn a_checkpoint_from_before_the_observation_key_keeps_its_observation() {
    let mut ck = Checkpoint::load(&reference()).unwrap();
    ck.meta.config["sim"]
        .as_object_mut()
        .unwrap()
        .remove("observation");
    let dir = tmp("old-observation");
    let p = dir.join("old.safetensors");
    std::fs::write(&p, ck.to_bytes().unwrap()).unwrap();
    let loaded = epersist_config::upgrade::load(&p).unwrap();
    assert_eq!(
        loaded.meta.config["sim"]["observation"],
        serde_json::json!(["pitch", "pitch_rate"])
    );
}
