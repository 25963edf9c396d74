//! The README's two commands share one build: every crate `cargo run --release -- train`
//! compiles is compiled by `cargo test --workspace --release` with the same features, so the
//! second command compiles none of them again (a crate whose features differ is rebuilt, and with
//! it everything above it: rayon, burn-*, rapier3d). Reads both unit graphs from cargo itself
//! (`--unit-graph`, which plans the build without compiling anything).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// Package, target and kind → the feature sets it is compiled with, for compile units.
type Units = BTreeMap<(String, String, String), BTreeSet<Vec<String>>>;

fn unit_graph(args: &[&str]) -> Units {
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
    let mut units = Units::new();
    for u in graph["units"].as_array().expect("units") {
        if u["mode"] != "build" {
            continue;
        }
        let pkg = u["pkg_id"].as_str().unwrap_or_default();
        let name = pkg.rsplit('#').next().unwrap_or(pkg).to_string();
        let target = u["target"]["name"].as_str().unwrap_or_default().to_string();
        let kind = u["target"]["kind"].to_string();
        let features = u["features"]
            .as_array()
            .map(|f| {
                f.iter()
                    .filter_map(|x| x.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        units
            .entry((name, target, kind))
            .or_default()
            .insert(features);
    }
    units
}

#[test]
fn the_test_command_compiles_no_crate_of_the_train_command_again() {
    let run = unit_graph(&["build"]);
    let test = unit_graph(&["test", "--workspace", "--no-run"]);
    assert!(
        run.keys()
            .any(|(name, _, _)| name.starts_with("burn-core@")),
        "the train build plan has no burn-core: the check reads the wrong graph"
    );
    let differing: Vec<String> = run
        .iter()
        .filter(|(k, feats)| test.get(*k).is_none_or(|t| t.is_disjoint(feats)))
        .map(|((name, target, _), feats)| {
            format!(
                "{name} ({target}): train {feats:?}, test {:?}",
                test.get(&(name.clone(), target.clone(), String::new()))
            )
        })
        .collect();
    assert!(
        differing.is_empty(),
        "compiled twice because their features differ:\n{}",
        differing.join("\n")
    );
}
