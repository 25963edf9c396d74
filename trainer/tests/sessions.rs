//! The shell sessions the README and the guide show with their output (their `console` blocks)
//! run as shown, by trycmd, against the `epersist` binary: each file is copied into a scratch
//! directory of its own, which its commands run in (so the runs they start write nothing into
//! the repository), and a session whose output no longer matches fails here.

use std::path::Path;

/// Runs `files` (relative to the workspace root) as trycmd cases, each in a scratch directory.
fn run(name: &str, files: &[&str]) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let scratch =
        std::env::temp_dir().join(format!("epersist-sessions-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    let cases = trycmd::TestCases::new();
    cases
        .register_bin("epersist", Path::new(env!("CARGO_BIN_EXE_epersist")))
        .env("NO_COLOR", "1")
        .timeout(std::time::Duration::from_secs(300));
    for file in files {
        let stem = Path::new(file)
            .file_stem()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        let dir = scratch.join(&stem);
        // trycmd runs a file's commands in its `X.in/` directory when there is one (else in
        // this process's directory, the crate's).
        std::fs::create_dir_all(dir.join(format!("{stem}.in"))).unwrap();
        let copy = dir.join(format!("{stem}.md"));
        std::fs::copy(root.join(file), &copy).unwrap();
        cases.case(copy);
    }
    cases.run();
    let _ = std::fs::remove_dir_all(&scratch);
}

#[test]
fn the_readme_quick_start_runs_as_shown() {
    run("readme", &["README.md"]);
}

#[test]
fn the_guides_sessions_run_as_shown() {
    run("guide", &["docs/src/getting-started.md"]);
}
