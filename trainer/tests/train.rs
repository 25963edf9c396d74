//! `train` and `eval` end to end on short runs: files, summary, refusals, JSON shape.

use epersist_trainer::config::{EnvName, TrainConfig};
use epersist_trainer::evaluate::{EvalArgs, eval};
use epersist_trainer::train::{RunOptions, train};

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("epersist-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn short(env: EnvName, steps: u64) -> TrainConfig {
    let mut c = TrainConfig::defaults_for(env);
    c.steps = steps;
    c.eval.interval_steps = steps / 2;
    c.eval.episodes = 3;
    c
}

#[test]
fn a_short_robot_run_writes_checkpoints_config_and_summary() {
    let dir = tmp("robot");
    let cfg = short(EnvName::Twsbr, 8_192);
    let s = train(&cfg, &RunOptions { out: Some(dir.clone()), quiet: true }).unwrap();
    assert!(s.steps >= 8_192 && s.episodes > 0);
    for f in ["latest.safetensors", "best.safetensors", "config.toml", "summary.json"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for k in ["steps", "episodes", "wall_s", "target_reached", "best_eval_return", "max_return"] {
        assert!(summary.get(k).is_some(), "summary.json lacks {k}");
    }
    assert_eq!(summary["max_return"], 1000.0);
    // The resolved config is written and reads back to the same run.
    let written = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let back: TrainConfig = toml::from_str(&written).unwrap();
    assert_eq!(back, cfg);
    // A second run into the same directory is refused instead of overwriting it.
    let e = train(&cfg, &RunOptions { out: Some(dir.clone()), quiet: true }).unwrap_err().to_string();
    assert!(e.contains("already holds a run"), "{e}");

    // eval's JSON line has the documented shape.
    let args = EvalArgs { controllers: vec![dir.join("best.safetensors")], episodes: 2, seed: 3, duration: Some(1.0), json: true };
    let r = eval(&args).unwrap();
    let v = serde_json::to_value(&r).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["seed"], 3);
    let c = &v["controllers"][0];
    for k in ["name", "success_rate", "mean_return", "max_return", "normalized_score", "drift_m"] {
        assert!(c.get(k).is_some(), "controller entry lacks {k}");
    }
    assert_eq!(c["max_return"], 100.0, "1 s at 100 decisions/s");
}

#[test]
fn eval_refuses_a_missing_checkpoint_naming_it() {
    let args = EvalArgs { controllers: vec!["/nonexistent/best.safetensors".into()], episodes: 1, seed: 0, duration: None, json: false };
    let e = format!("{:#}", eval(&args).unwrap_err());
    assert!(e.contains("/nonexistent/best.safetensors"), "{e}");
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let run = |name: &str| {
        let dir = tmp(name);
        let s = train(&short(EnvName::Cartpole, 4_000), &RunOptions { out: Some(dir.clone()), quiet: true }).unwrap();
        (s.episodes, std::fs::read(dir.join("latest.safetensors")).unwrap())
    };
    assert_eq!(run("seed-a"), run("seed-b"));
}
