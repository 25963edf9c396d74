//! Format 3's integrity check: any changed byte of a checkpoint's tensors or metadata is refused
//! by the reader with a message that says the file was damaged, instead of loading a different
//! controller; an intact file round-trips exactly.

use std::path::{Path, PathBuf};

use epersist_checkpoint::{Checkpoint, CheckpointError, FORMAT_VERSION, INTEGRITY_FIELD};

fn reference_bytes() -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../firmware/policy/reference.safetensors");
    std::fs::read(p).unwrap()
}

/// Where the tensor data starts (after the 8-byte length and the JSON header).
fn data_start(bytes: &[u8]) -> usize {
    8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize
}

fn load(bytes: &[u8]) -> Result<Checkpoint, CheckpointError> {
    Checkpoint::from_bytes(bytes, Path::new("edited.safetensors"))
}

/// `bytes` with the first `from` in the header replaced by `to` of the same length.
fn edit_header(bytes: &[u8], from: &str, to: &str) -> Vec<u8> {
    assert_eq!(from.len(), to.len());
    let end = data_start(bytes);
    let header = std::str::from_utf8(&bytes[8..end]).unwrap();
    assert!(header.contains(from), "{from} not in the header");
    let mut out = bytes[..8].to_vec();
    out.extend_from_slice(header.replacen(from, to, 1).as_bytes());
    out.extend_from_slice(&bytes[end..]);
    out
}

fn assert_damaged(result: Result<Checkpoint, CheckpointError>) {
    let e = result.unwrap_err().to_string();
    assert!(
        e.contains("edited.safetensors") && e.contains("integrity check failed"),
        "{e}"
    );
}

#[test]
fn the_reference_is_format_3_and_round_trips_exactly() {
    let bytes = reference_bytes();
    let ck = load(&bytes).unwrap();
    assert_eq!(ck.meta.format_version, FORMAT_VERSION);
    assert_eq!(ck.meta.learner.as_ref().unwrap().kind, "a2c");
    assert_eq!(ck.meta.planned_steps, Some(600_000));
    assert!(ck.to_bytes().unwrap() == bytes);
}

#[test]
fn one_flipped_bit_in_any_tensor_byte_is_refused() {
    let bytes = reference_bytes();
    let start = data_start(&bytes);
    // The first, a middle and the last byte of the data, and a low mantissa bit (the kind of
    // flip that changes a weight by a part in ten million and would load unnoticed).
    for at in [start, (start + bytes.len()) / 2, bytes.len() - 1] {
        for bit in [0, 7] {
            let mut b = bytes.clone();
            b[at] ^= 1 << bit;
            assert_damaged(load(&b));
        }
    }
}

#[test]
fn an_edited_activation_or_action_bound_is_refused() {
    let bytes = reference_bytes();
    assert_damaged(load(&edit_header(&bytes, "\\\"tanh\\\"", "\\\"relu\\\"")));
    assert_damaged(load(&edit_header(
        &bytes,
        "\\\"low\\\":[-1.0]",
        "\\\"low\\\":[-9.0]",
    )));
    assert_damaged(load(&edit_header(
        &bytes,
        "\\\"steps\\\":600",
        "\\\"steps\\\":700",
    )));
}

#[test]
fn a_format_3_file_without_its_hash_or_learner_is_refused() {
    let bytes = reference_bytes();
    // Renaming the field (same length) leaves the file without its hash.
    let renamed = edit_header(&bytes, INTEGRITY_FIELD, "integritz");
    let e = load(&renamed).unwrap_err().to_string();
    assert!(e.contains("without its integrity hash"), "{e}");
    // A checkpoint written without a learner (hashed correctly) is still not a format 3 one.
    let mut ck = load(&bytes).unwrap();
    ck.meta.learner = None;
    let e = load(&ck.to_bytes().unwrap()).unwrap_err().to_string();
    assert!(e.contains("must name its learner"), "{e}");
}

#[test]
fn an_older_format_has_no_hash_and_still_loads() {
    let mut ck = load(&reference_bytes()).unwrap();
    ck.meta.format_version = 2;
    ck.meta.learner = None;
    ck.meta.planned_steps = None;
    let bytes = ck.to_bytes().unwrap();
    let header = std::str::from_utf8(&bytes[8..data_start(&bytes)]).unwrap();
    assert!(!header.contains(INTEGRITY_FIELD));
    assert_eq!(load(&bytes).unwrap().meta.format_version, 2);
}

#[test]
fn a_version_edited_down_does_not_switch_the_check_off() {
    // One bit, '3' → '2': the hash covers the digit, so the file is refused as damaged.
    let bytes = reference_bytes();
    let edited = edit_header(&bytes, "format_version\\\":3", "format_version\\\":2");
    assert_damaged(load(&edited));
}
