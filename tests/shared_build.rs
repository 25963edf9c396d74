//! The README's two commands share one build: every unit `cargo run --release -- train`
//! compiles is compiled identically by `cargo test --workspace --release` — same package,
//! target, features, profile and, recursively, the same dependencies — so the second command
//! compiles none of them again. (A crate whose features differ is rebuilt, and with it everything
//! above it: one host-side `getrandom` with other features once rebuilt all of Burn.) Reads both
//! unit graphs from cargo itself (`--unit-graph`, which plans the build without compiling).

use std::collections::{BTreeMap, BTreeSet};
use std::hash::{DefaultHasher, Hash, Hasher};
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// The units of a build plan, each as its identity (a hash of everything cargo compiles it
/// with, its dependencies' identities included) mapped to a readable description.
fn unit_graph(args: &[&str]) -> BTreeMap<u64, String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // A separate target directory: planning needs no build output, and the outer `cargo test`
    // may hold the workspace's.
    let target = std::env::temp_dir().join("epersist-unit-graph");
    let out = Command::new(env!("CARGO"))
        .args(args)
        .args([
            "--release",
            "--unit-graph",
            "-Z",
            "unstable-options",
            "--offline",
        ])
        .arg("--target-dir")
        .arg(&target)
        .current_dir(root)
        // `--unit-graph` is unstable; it only prints the plan.
        .env("RUSTC_BOOTSTRAP", "1")
        .output()
        .expect("cargo runs");
    assert!(
        out.status.success(),
        "cargo {args:?} --unit-graph failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let graph: Value = serde_json::from_slice(&out.stdout).expect("unit graph is JSON");
    let units = graph["units"].as_array().expect("units");
    let mut ids: Vec<Option<u64>> = vec![None; units.len()];
    fn id(i: usize, units: &[Value], ids: &mut Vec<Option<u64>>) -> u64 {
        if let Some(h) = ids[i] {
            return h;
        }
        let u = &units[i];
        let mut deps: Vec<u64> = u["dependencies"]
            .as_array()
            .map(|d| {
                d.iter()
                    .filter_map(|d| d["index"].as_u64())
                    .map(|j| id(j as usize, units, ids))
                    .collect()
            })
            .unwrap_or_default();
        deps.sort();
        let own = serde_json::json!([
            u["pkg_id"],
            u["target"]["name"],
            u["target"]["kind"],
            u["mode"],
            u["features"],
            u["profile"],
            u["platform"],
            deps
        ]);
        // SipHash with fixed keys: the same in both graphs of this process.
        let mut h = DefaultHasher::new();
        own.to_string().hash(&mut h);
        let h = h.finish();
        ids[i] = Some(h);
        h
    }
    (0..units.len())
        .map(|i| {
            let u = &units[i];
            let pkg = u["pkg_id"].as_str().unwrap_or_default();
            let what = format!(
                "{} ({} {}, opt-level {})",
                pkg.rsplit('#').next().unwrap_or(pkg),
                u["target"]["kind"],
                u["mode"],
                u["profile"]["opt_level"]
            );
            (id(i, units, &mut ids), what)
        })
        .collect()
}

#[test]
fn the_test_command_compiles_no_unit_of_the_train_command_again() {
    let run = unit_graph(&["build"]);
    let test = unit_graph(&["test", "--workspace", "--no-run"]);
    assert!(
        run.values().any(|w| w.starts_with("burn-core@")),
        "the train build plan has no burn-core: the check reads the wrong graph"
    );
    let again: BTreeSet<&String> = run
        .iter()
        .filter(|(id, _)| !test.contains_key(*id))
        .map(|(_, what)| what)
        .collect();
    assert!(
        again.is_empty(),
        "`cargo test --workspace --release` would compile these again (features or dependencies differ from the train build's):\n{}",
        again
            .iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    );
}
