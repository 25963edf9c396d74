//! Embeds the policy: `EPERSIST_POLICY` names an exported `.rs` file (from `epersist export`,
//! which records its measured fixed-point error); a checkpoint is refused with the command that
//! exports it. Unset, the committed reference `reference.q15.rs` is used. Relative paths are taken from the workspace root. A missing or
//! corrupt file fails this build only, naming the file and the problem.

use std::path::PathBuf;

/// Fails this build only; `why` names the file.
fn fail(why: impl std::fmt::Display) -> ! {
    eprintln!("error: EPERSIST_POLICY: {why}");
    std::process::exit(1);
}

fn main() {
    println!("cargo:rerun-if-env-changed=EPERSIST_POLICY");
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let root = manifest.join("../..");
    let path = match std::env::var_os("EPERSIST_POLICY") {
        Some(p) if !p.is_empty() => {
            let p = PathBuf::from(p);
            if p.is_absolute() { p } else { root.join(p) }
        }
        _ => manifest.join("reference.q15.rs"),
    };
    println!("cargo:rerun-if-changed={}", path.display());
    let source = epersist_export::embed::embed_source(&path).unwrap_or_else(|e| fail(e));
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("set by cargo")).join("policy.rs");
    std::fs::write(&out, source).unwrap_or_else(|e| fail(format!("{}: {e}", out.display())));
}
