//! `train` and `eval` end to end on short runs: files, summary, refusals, JSON shape.

use epersist_config::train::{EnvName, TrainConfig};
use epersist_recipe::training::{RunOptions, train};
use epersist_trainer::cmd::eval::{EvalArgs, eval};

mod common;
use common::Scratch;

/// This test's scratch directory: a fresh path, not created, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::unmade("train", name)
}

fn opts(dir: &std::path::Path, resume: bool) -> RunOptions {
    RunOptions {
        out: Some(dir.to_path_buf()),
        quiet: true,
        resume,
    }
}

fn short(env: EnvName, steps: u64) -> TrainConfig {
    short_with(env, steps, &[])
}

/// [`short`] with `--set`s, resolved as the command line resolves them.
fn short_with(env: EnvName, steps: u64, sets: &[&str]) -> TrainConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let mut c = epersist_config::train::resolve(None, &sets, None, env).unwrap();
    c.steps = steps;
    c.eval.interval_steps = steps / 2;
    c.eval.episodes = 3;
    c
}

#[test]
fn a_short_robot_run_writes_checkpoints_config_and_summary() {
    let dir = tmp("robot");
    let cfg = short(EnvName::Twsbr, 8_192);
    let s = train(&cfg, &opts(&dir, false)).unwrap();
    assert!(s.steps >= 8_192 && s.episodes > 0);
    for f in [
        "latest.safetensors",
        "best.safetensors",
        "config.toml",
        "summary.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for k in [
        "steps",
        "episodes",
        "wall_s",
        "target_reached",
        "best_eval_return",
        "max_return",
    ] {
        assert!(summary.get(k).is_some(), "summary.json lacks {k}");
    }
    assert_eq!(summary["max_return"], 1000.0);
    // The resolved config is written and reads back to the same run.
    let written = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let back: TrainConfig = toml::from_str(&written).unwrap();
    assert_eq!(back, cfg);
    // A second run into the same directory is refused instead of overwriting it.
    let e = train(&cfg, &opts(&dir, false)).unwrap_err().to_string();
    assert!(e.contains("not empty"), "{e}");

    // eval's JSON line has the documented shape.
    let best = dir.join("best.safetensors");
    let args = EvalArgs {
        episodes: 2,
        seed: 3,
        duration: Some(1.0),
        json: true,
        ..EvalArgs::new(&[best.to_str().unwrap()])
    };
    let r = eval(&args).unwrap();
    let v = serde_json::to_value(&r).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["seed"], 3);
    let c = &v["controllers"][0];
    for k in [
        "name",
        "success_rate",
        "mean_return",
        "max_return",
        "normalized_score",
        "drift_m",
    ] {
        assert!(c.get(k).is_some(), "controller entry lacks {k}");
    }
    assert_eq!(c["max_return"], 100.0, "1 s at 100 decisions/s");
}

#[test]
fn eval_refuses_a_missing_checkpoint_naming_it() {
    let e = format!(
        "{:#}",
        eval(&EvalArgs::new(&["/nonexistent/best.safetensors"])).unwrap_err()
    );
    assert!(e.contains("/nonexistent/best.safetensors"), "{e}");
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let run = |name: &str| {
        let dir = tmp(name);
        let s = train(&short(EnvName::Cartpole, 4_000), &opts(&dir, false)).unwrap();
        (
            s.episodes,
            std::fs::read(dir.join("latest.safetensors")).unwrap(),
        )
    };
    assert_eq!(run("seed-a"), run("seed-b"));
}

/// CRC-32C (Castagnoli), bitwise: the checksum TFRecord framing uses.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn masked(crc: u32) -> u32 {
    (crc.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// Splits a TensorBoard event file into its records, checking both CRCs of each.
fn records(bytes: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let len_bytes = &bytes[i..i + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let len_crc = u32::from_le_bytes(bytes[i + 8..i + 12].try_into().unwrap());
        assert_eq!(
            len_crc,
            masked(crc32c(len_bytes)),
            "bad length CRC at byte {i}"
        );
        let data = &bytes[i + 12..i + 12 + len];
        let data_crc = u32::from_le_bytes(bytes[i + 12 + len..i + 16 + len].try_into().unwrap());
        assert_eq!(data_crc, masked(crc32c(data)), "bad data CRC at byte {i}");
        out.push(data);
        i += 16 + len;
    }
    out
}

#[test]
fn a_short_run_writes_tensorboard_records_with_valid_crcs_and_the_tags() {
    let dir = tmp("tb");
    let mut cfg = short(EnvName::Twsbr, 12_800);
    cfg.eval.interval_steps = 6_400;
    train(&cfg, &opts(&dir, false)).unwrap();
    let bytes = event_file(&dir);
    let recs = records(&bytes);
    assert!(recs.len() > 10, "only {} records", recs.len());
    let all: Vec<u8> = recs.concat();
    let has = |tag: &str| all.windows(tag.len()).any(|w| w == tag.as_bytes());
    for tag in [
        "rollout/ep_return",
        "train/value_loss",
        "train/policy_loss",
        "train/entropy",
        "train/explained_variance",
        "train/lr",
        "time/steps_per_s",
        "eval/return",
        "eval/success_rate",
    ] {
        assert!(has(tag), "no `{tag}` record");
    }
    // Item 11 of the reliability issue: the last periodic evaluation (at 12,800) is the final
    // one, logged once — two evaluations at 6,400 and 12,800, not three records.
    assert_eq!(count_tag(&recs, "eval/return"), 2);
}

/// The bytes of the run's one TensorBoard event file.
fn event_file(dir: &std::path::Path) -> Vec<u8> {
    let files: Vec<_> = std::fs::read_dir(dir.join("tb"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().contains("tfevents"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    std::fs::read(&files[0]).unwrap()
}

/// How many records carry `tag`.
fn count_tag(recs: &[&[u8]], tag: &str) -> usize {
    recs.iter()
        .filter(|r| r.windows(tag.len()).any(|w| w == tag.as_bytes()))
        .count()
}

#[test]
fn track_episodes_in_the_training_evaluation_are_logged_and_kept_in_the_config() {
    let dir = tmp("track-eval");
    let cfg = short_with(EnvName::Twsbr, 6_400, &["eval.track_episodes=2"]);
    assert_eq!(cfg.eval.track_episodes, 2);
    train(&cfg, &opts(&dir, false)).unwrap();
    let bytes = event_file(&dir);
    let recs = records(&bytes);
    let count = |tag: &str| count_tag(&recs, tag);
    // Both evaluations (at 3,200 and 6,400 steps) ran the speed profile beside their own
    // episodes; an early policy may fall in it, so the error is logged when it has one.
    assert_eq!(count("eval/track_success_rate"), 2);
    assert_eq!(count("eval/return"), 2);
    let written = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(written.contains("track_episodes = 2"), "{written}");
    // Without track episodes the key is left out, so configurations from before it read alike.
    let mut plain = short(EnvName::Twsbr, 6_400);
    plain.eval.track_episodes = 0;
    let plain = plain.to_toml();
    assert!(!plain.contains("track_episodes"), "{plain}");
    // CartPole has no speed command to follow.
    let mut cart = short(EnvName::Cartpole, 1_000);
    cart.eval.track_episodes = 1;
    let e = cart.validate().unwrap_err().to_string();
    assert!(e.contains("eval.track_episodes"), "{e}");
}

#[test]
fn start_fraction_skips_the_early_evaluations_and_trains_the_same_policy() {
    // Points every 1,600 steps to 6,400; the second run skips those in its first half.
    let run = |name: &str, share: &str| {
        let dir = tmp(name);
        let mut cfg = short_with(EnvName::Twsbr, 6_400, &[share]);
        cfg.eval.interval_steps = 1_600;
        train(&cfg, &opts(&dir, false)).unwrap();
        let evaluations = count_tag(&records(&event_file(&dir)), "eval/return");
        let latest = epersist_checkpoint::Checkpoint::load(&dir.join("latest.safetensors"));
        let best = epersist_checkpoint::Checkpoint::load(&dir.join("best.safetensors"));
        let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        (evaluations, latest.unwrap(), best.unwrap(), config)
    };
    let (all, latest_all, _, config_all) = run("start-all", "eval.start_fraction=0");
    let (later, latest_later, best_later, config_later) =
        run("start-half", "eval.start_fraction=0.5");
    assert_eq!((all, later), (4, 3));
    assert_eq!(latest_all.tensors, latest_later.tensors);
    assert!(best_later.meta.steps >= 3_200, "{}", best_later.meta.steps);
    // The share is recorded when set, and left out at 0 (configurations from before read alike).
    assert!(
        config_later.contains("start_fraction = 0.5"),
        "{config_later}"
    );
    assert!(!config_all.contains("start_fraction"), "{config_all}");
    let mut bad = short(EnvName::Twsbr, 6_400);
    bad.eval.start_fraction = 1.5;
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("eval.start_fraction"), "{e}");
}

#[test]
fn keep_checkpoints_keeps_each_evaluations_checkpoint_in_training_order() {
    let dir = tmp("keep");
    let cfg = short_with(EnvName::Twsbr, 6_400, &["eval.keep_checkpoints=true"]);
    assert!(cfg.eval.keep_checkpoints);
    train(&cfg, &opts(&dir, false)).unwrap();
    let mut kept: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("eval-"))
        .collect();
    kept.sort();
    // One per evaluation (at 3,200 and 6,400 steps), each named by its own step count.
    assert_eq!(kept.len(), 2, "{kept:?}");
    for name in &kept {
        let ck = epersist_checkpoint::Checkpoint::load(&dir.join(name)).unwrap();
        assert_eq!(
            name,
            &epersist_recipe::training::kept_checkpoint_name(ck.meta.steps)
        );
    }
    let read = |n: &str| std::fs::read(dir.join(n)).unwrap();
    assert_eq!(read(&kept[1]), read("latest.safetensors"));
    assert!(kept.iter().any(|n| read(n) == read("best.safetensors")));
    let written = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(written.contains("keep_checkpoints = true"), "{written}");
    // Off, the key is left out of the configuration.
    assert!(
        !short(EnvName::Twsbr, 6_400)
            .to_toml()
            .contains("keep_checkpoints")
    );
}

#[test]
fn an_unwritable_output_directory_is_refused_before_training() {
    let e = train(
        &short(EnvName::Cartpole, 1000),
        &opts(std::path::Path::new("/proc/epersist-no"), false),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("/proc/epersist-no"), "{e}");
}

/// `epersist train` on CartPole in `dir` until `signal` (`INT`, `TERM`) arrives; its exit status.
fn train_until(dir: &std::path::Path, signal: &str) -> std::process::ExitStatus {
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_epersist"))
        .args([
            "train",
            "--env",
            "cartpole",
            "--quiet",
            "--steps",
            "100000000",
            "--out",
        ])
        .arg(dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The handler is installed right after the TensorBoard directory is created.
    let t0 = std::time::Instant::now();
    while !dir.join("tb").exists() && t0.elapsed() < std::time::Duration::from_secs(60) {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let status = std::process::Command::new("kill")
        .args([&format!("-{signal}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--resume"), "{err}");
    out.status
}

#[test]
fn sigint_and_sigterm_stop_cleanly_save_latest_and_exit_130_and_143() {
    for (signal, code, number) in [("INT", 130, 2), ("TERM", 143, 15)] {
        let dir = tmp(&format!("sig{signal}"));
        let status = train_until(&dir, signal);
        assert_eq!(status.code(), Some(code), "SIG{signal}: {status:?}");
        let ck = epersist_checkpoint::Checkpoint::load(&dir.join("latest.safetensors")).unwrap();
        assert!(ck.meta.steps > 0);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(summary["interrupted"], true);
        assert_eq!(summary["signal"], number);
    }
}

#[test]
fn a_resume_with_a_new_evaluation_interval_evaluates_and_saves_on_the_new_schedule() {
    let dir = tmp("resume-interval");
    // A first part whose periodic evaluation would come only after a billion steps.
    let mut first = short(EnvName::Cartpole, 4_000);
    first.eval.interval_steps = 1_000_000_000;
    train(&first, &opts(&dir, false)).unwrap();
    let mut rest = first.clone();
    rest.steps = 12_000;
    rest.eval.interval_steps = 2_000;
    train(&rest, &opts(&dir, true)).unwrap();
    let ck = epersist_checkpoint::Checkpoint::load(&dir.join("latest.safetensors")).unwrap();
    let next = ck.meta.state["trainer"]["next_eval"].as_u64().unwrap();
    assert!(
        next <= ck.meta.steps + 2_000,
        "the old schedule was kept: next evaluation at {next}, {} steps done",
        ck.meta.steps
    );
    assert_eq!(ck.meta.config["eval"]["interval_steps"], 2_000);
}

#[test]
fn a_resumed_run_matches_an_uninterrupted_one() {
    let mut whole = short(EnvName::Twsbr, 12_800);
    whole.eval.interval_steps = 6_400;
    // Batches of 16 × 8 steps: both budgets are whole numbers of them.
    whole.envs = 16;
    // The first part has a smaller budget; a linear schedule would decay over it instead.
    whole.agent.a2c_mut().unwrap().lr_schedule = epersist_agent::config::LrSchedule::Constant;
    let a = tmp("resume-a");
    train(&whole, &opts(&a, false)).unwrap();
    let b = tmp("resume-b");
    let mut first = whole.clone();
    first.steps = 6_400;
    train(&first, &opts(&b, false)).unwrap();
    // Resuming continues the step count from the checkpoint and ends where `a` ended.
    let s = train(&whole, &opts(&b, true)).unwrap();
    assert_eq!(s.steps, 12_800);
    let ca = epersist_checkpoint::Checkpoint::load(&a.join("latest.safetensors")).unwrap();
    let cb = epersist_checkpoint::Checkpoint::load(&b.join("latest.safetensors")).unwrap();
    assert_eq!(
        (ca.meta.steps, ca.meta.updates, ca.meta.episodes),
        (cb.meta.steps, cb.meta.updates, cb.meta.episodes)
    );
    assert_eq!(
        ca.tensors, cb.tensors,
        "parameters, normaliser and optimizer state differ"
    );
    assert_eq!(ca.meta.state, cb.meta.state);
}

#[test]
fn resuming_without_a_checkpoint_is_refused_naming_the_file() {
    let dir = tmp("resume-none");
    std::fs::create_dir_all(&dir).unwrap();
    let e = format!(
        "{:#}",
        train(&short(EnvName::Cartpole, 1000), &opts(&dir, true)).unwrap_err()
    );
    assert!(e.contains("latest.safetensors"), "{e}");
}

/// CartPole whose observations turn NaN after a shared number of steps, to inject a fault.
#[derive(Clone)]
struct Faulty {
    inner: epersist_env::CartPole,
    steps: std::sync::Arc<std::sync::atomic::AtomicU64>,
    after: u64,
}

impl epersist_env::Env for Faulty {
    fn observation_space(&self) -> &epersist_env::BoxSpace {
        self.inner.observation_space()
    }
    fn action_space(&self) -> &epersist_env::Space {
        self.inner.action_space()
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), epersist_env::EnvError> {
        self.inner.reset(seed, obs)
    }
    fn step(
        &mut self,
        a: &[f32],
        obs: &mut [f32],
    ) -> Result<epersist_env::Step, epersist_env::EnvError> {
        let s = self.inner.step(a, obs)?;
        if self.steps.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= self.after {
            obs.fill(f32::NAN);
        }
        Ok(s)
    }
}

impl epersist_evaluation::envs::SimEnv for Faulty {
    fn step_seconds(&self) -> f32 {
        epersist_evaluation::envs::SimEnv::step_seconds(&self.inner)
    }
    fn sample(&self) -> (f32, f32) {
        epersist_evaluation::envs::SimEnv::sample(&self.inner)
    }
    fn begin(
        &mut self,
        seed: u64,
        scenario: Option<epersist_evaluation::envs::Scenario>,
        obs: &mut [f32],
    ) -> anyhow::Result<()> {
        anyhow::ensure!(scenario.is_none(), "no scenarios");
        Ok(epersist_env::Env::reset(self, Some(seed), obs)?)
    }
    fn disturb(
        &mut self,
        _: u64,
        _: Option<epersist_evaluation::envs::Scenario>,
        _: u32,
    ) -> Result<(), epersist_env::EnvError> {
        Ok(())
    }
    fn robot(&self) -> Option<&epersist_robot::RobotEnvConfig> {
        None
    }
}

#[test]
fn nan_injection_stops_the_run_and_leaves_best_and_latest_loadable() {
    use epersist_env::Env;
    let dir = tmp("nan");
    let mut cfg = short(EnvName::Cartpole, 100_000);
    cfg.eval.interval_steps = 2_000;
    let steps = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let proto = Faulty {
        inner: epersist_env::CartPole::new(),
        steps: steps.clone(),
        after: 5_000,
    };
    // Evaluation episodes step the same counter; the fault starts once 5,000 steps were taken.
    let err = epersist_recipe::training::train_with(&cfg, &opts(&dir, false), || proto.clone())
        .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("non-finite") && msg.contains("update"),
        "{msg}"
    );
    for name in ["latest.safetensors", "best.safetensors"] {
        let ck = epersist_checkpoint::Checkpoint::load(&dir.join(name)).unwrap();
        assert!(ck.meta.steps >= 2_000, "{name} at {} steps", ck.meta.steps);
        assert!(
            ck.tensors
                .values()
                .all(|t| t.data.iter().all(|v| v.is_finite()))
        );
    }
    let _ = proto.inner.observation_space();
}

#[test]
fn pendulum_trains_evaluates_by_its_mean_return_and_exports() {
    let dir = tmp("pendulum");
    let mut cfg = TrainConfig::defaults_for(EnvName::Pendulum);
    cfg.steps = 16_000;
    cfg.eval.interval_steps = 8_000;
    cfg.eval.episodes = 3;
    let s = train(&cfg, &opts(&dir, false)).unwrap();
    assert_eq!(s.env, "pendulum");
    assert!(s.steps >= 16_000);
    // Pendulum never terminates: every episode is 200 steps, its return the negative cost.
    assert!(
        s.final_eval_return < 0.0 && s.final_eval_return > -2000.0,
        "{s:?}"
    );
    let ck = epersist_checkpoint::Checkpoint::load(&dir.join("best.safetensors")).unwrap();
    assert_eq!(ck.meta.env.name, "pendulum");
    let report = eval(&EvalArgs {
        episodes: 4,
        ..EvalArgs::new(&[dir.join("best.safetensors").to_str().unwrap()])
    })
    .unwrap();
    let r = report.controllers[0].mean_return;
    assert!(r < 0.0 && r > -2000.0, "mean return {r}");
    // Exported for the kernel alone (no loop contract), with its check recorded.
    let args = epersist_trainer::cmd::export::ExportArgs {
        checkpoint: dir.join("best.safetensors"),
        format: epersist_export::quantize::QFormat::Q15,
        out: Some(dir.join("pendulum.q15.rs")),
        report: false,
        episodes: 4,
    };
    epersist_trainer::cmd::export::export(&args).unwrap();
    let text = std::fs::read_to_string(dir.join("pendulum.q15.rs")).unwrap();
    assert!(text.contains("epersist_qmlp::q_policy!") && text.contains("// Export check: passed"));
}
