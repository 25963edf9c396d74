//! `epersist train`: the training run (A2C or PPO, through the one learner loop) with
//! evaluation, checkpoints and a summary.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use epersist_agent::a2c::AgentError;
use epersist_agent::callbacks::{
    Callback, CallbackError, EvalCallback, EvalState, LoopContext, ProgressBar, ResumePoint,
    SaveRequest, Scored, StopOnInterrupt, StopOnReturnThreshold, TensorBoard, truncate_after,
};
use epersist_agent::learn::{LearnOptions, learn};
use epersist_agent::learner::Learner;
use epersist_checkpoint::Checkpoint;
use epersist_checkpoint::atomic::write_atomic;
use epersist_env::VecEnv;
use serde::Serialize;

use crate::chosen_learner::ChosenLearner;
use crate::run_lock::{LOCK_NAME, RunLock};
use epersist_config::train::{AgentConfig, EVAL_SEED_OFFSET, TrainConfig};
use epersist_evaluation::envs::{Scenario, SimEnv, WithEnv, with_env};
use epersist_evaluation::episodes::{EvalSummary, run_episodes, run_scenario, score_scale};

/// Where and how a run writes.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run directory (`None`: a fresh `runs/<env>-seed<seed>[-k]`).
    pub out: Option<PathBuf>,
    /// No progress bar.
    pub quiet: bool,
    /// Continue the run in `out` from its `latest` checkpoint.
    pub resume: bool,
}

/// The run's end-of-training summary, also written to `summary.json` (the paper's Table 3).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Environment name.
    pub env: String,
    /// Run seed.
    pub seed: u64,
    /// Environment steps taken.
    pub steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Gradient updates.
    pub updates: u64,
    /// Wall time of training, seconds (the final evaluation and save included).
    pub wall_s: f64,
    /// Environment steps of this invocation per second of its wall time, evaluations included.
    pub steps_per_s: f64,
    /// Seconds spent in evaluations (the periodic ones and the final one).
    pub eval_s: f64,
    /// Environment steps per second of rollout and update alone (wall time minus evaluations).
    pub train_steps_per_s: f64,
    /// Whether `target_return` was reached (false when none was set).
    pub target_reached: bool,
    /// Stopped early by SIGINT (Ctrl-C) or SIGTERM (`latest` holds the state at the stop).
    pub interrupted: bool,
    /// The signal that stopped it (2: SIGINT, 15: SIGTERM), when one did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub signal: Option<i32>,
    /// Mean return of the last 20 training episodes.
    pub last20_mean_return: Option<f64>,
    /// The `best` checkpoint's deterministic evaluation mean return (chosen by the control score
    /// for the robots, by the return for CartPole).
    pub best_eval_return: f64,
    /// Final deterministic evaluation mean return (the `latest` checkpoint).
    pub final_eval_return: f64,
    /// Final evaluation success rate.
    pub final_success_rate: f64,
    /// Largest possible episode return.
    pub max_return: Option<f32>,
    /// The run directory.
    pub run_dir: PathBuf,
}

/// Picks and prepares the run directory and takes its lock, refusing one that holds a previous
/// run's checkpoints, cannot be written or is being trained in by another process, before any
/// training starts.
pub fn prepare_run_dir(
    out: Option<&Path>,
    cfg: &TrainConfig,
    resume: bool,
) -> anyhow::Result<(PathBuf, RunLock)> {
    if let Some(p) = out
        && p.to_str().is_none()
    {
        bail!(
            "run directory {}: the path is not valid UTF-8 (TensorBoard cannot write there)",
            p.display()
        );
    }
    let dir = match out {
        Some(p) => p.to_path_buf(),
        None => {
            // Claimed by creating it, so two runs started together take two directories.
            let base = PathBuf::from("runs").join(format!("{}-seed{}", cfg.env.as_str(), cfg.seed));
            std::fs::create_dir_all("runs")
                .context("run directory runs/ cannot be created or written")?;
            let mut d = base.clone();
            let mut k = 2;
            loop {
                match std::fs::create_dir(&d) {
                    Ok(()) => break d,
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                        d = PathBuf::from(format!("{}-{k}", base.display()));
                        k += 1;
                    }
                    Err(e) => {
                        return Err(e).with_context(|| {
                            format!("run directory {} cannot be created", d.display())
                        });
                    }
                }
            }
        }
    };
    // Checked before anything is created (a refused run writes nothing), and again under the
    // lock (another run may have started in the directory meanwhile).
    if !resume {
        refuse_used_dir(&dir)?;
    }
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("run directory {} cannot be created", dir.display()))?;
    // Creating the lock file also proves the directory writable.
    let lock = RunLock::acquire(&dir)?;
    if !resume {
        refuse_used_dir(&dir)?;
    }
    Ok((dir, lock))
}

/// A new run never writes into a directory that holds anything but a run lock: a previous run's
/// checkpoints (even with `latest` gone), its summary, or the user's own files.
fn refuse_used_dir(dir: &Path) -> anyhow::Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    let first = std::fs::read_dir(dir)
        .with_context(|| format!("run directory {} cannot be read", dir.display()))?
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| name != LOCK_NAME)
        .min();
    if let Some(name) = first {
        if stopped_before_first_checkpoint(dir) {
            bail!("{}", before_first_checkpoint(dir));
        }
        bail!(
            "{} is not empty (it holds `{name}`): a new run goes to a new or empty directory so nothing there is overwritten; choose another --out, or --resume {} to continue a run",
            dir.display(),
            dir.display()
        );
    }
    Ok(())
}

/// Whether `dir` holds a run that was stopped before it saved anything: its configuration, but
/// no checkpoint and no summary.
fn stopped_before_first_checkpoint(dir: &Path) -> bool {
    dir.join("config.toml").exists()
        && ["latest.safetensors", "best.safetensors", "summary.json"]
            .iter()
            .all(|f| !dir.join(f).exists())
}

/// What to do with the directory of a run that was stopped before its first checkpoint.
fn before_first_checkpoint(dir: &Path) -> String {
    format!(
        "{} holds a run that stopped before its first checkpoint (it has a config.toml but no latest.safetensors): there is nothing to resume; remove the directory to train there again, or choose another --out",
        dir.display()
    )
}

/// Trains with `cfg`, writing into the run directory; returns the summary.
pub fn train(cfg: &TrainConfig, opts: &RunOptions) -> anyhow::Result<Summary> {
    cfg.validate()?;
    with_env(cfg.env, &cfg.sim, Training { cfg, opts })
}

/// Trains with `cfg` on environments made by `make` instead of the one `cfg.env` names (for
/// custom environments; checkpoints still record `cfg.env`'s name).
pub fn train_with<E: SimEnv, F: Fn() -> E + Sync>(
    cfg: &TrainConfig,
    opts: &RunOptions,
    make: F,
) -> anyhow::Result<Summary> {
    cfg.validate()?;
    if opts.resume && opts.out.is_none() {
        bail!("resuming needs the run directory");
    }
    let (dir, _lock) = prepare_run_dir(opts.out.as_deref(), cfg, opts.resume)?;
    // The loop runs on one of rayon's workers: the rollout's fork-join and the update's
    // actor/critic join then hand work to the other worker directly, where from this thread
    // each would wake the pool (docs/results/2026-12-24-measurements.md, "Where the CartPole time went": 370 → 270 µs an update).
    rayon::scope(|_| run(cfg, opts, &dir, &make))
}

struct Training<'a> {
    cfg: &'a TrainConfig,
    opts: &'a RunOptions,
}

impl WithEnv for Training<'_> {
    type Output = Summary;
    fn run<E: SimEnv, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Summary> {
        train_with(self.cfg, self.opts, make)
    }
}

/// The run with the learner `cfg` chooses, restored from the run's `latest` checkpoint when
/// resuming.
fn run<E: SimEnv, F: Fn() -> E + Sync>(
    cfg: &TrainConfig,
    opts: &RunOptions,
    dir: &Path,
    make: F,
) -> anyhow::Result<Summary> {
    let mut envs = VecEnv::from_fn(cfg.envs, |_| make())?;
    let probe = make();
    let max_return = probe.max_episode_return();
    // Everything a resume needs is checked before anything in the run directory is written.
    let (mut agent, state) = if opts.resume {
        let path = dir.join("latest.safetensors");
        if stopped_before_first_checkpoint(dir) {
            bail!("--resume: {}", before_first_checkpoint(dir));
        }
        let ck = epersist_config::upgrade::load(&path).context("resuming")?;
        check_resume(&ck, cfg, probe.loop_config().as_ref(), &path)?;
        let agent = ChosenLearner::restore(cfg, &ck, &probe)
            .with_context(|| format!("resuming from {}", path.display()))?;
        // What `state.trainer` keeps: the segment and the evaluation schedule and selection.
        let mut state: ResumePoint = serde_json::from_value(ck.meta.state["trainer"].clone())
            .with_context(|| format!("{}: no trainer state to resume from", path.display()))?;
        // A run from before the control score chose `best` by its return: its selection starts
        // afresh.
        if state.eval.best_return.is_none() {
            state.eval.best = f64::NEG_INFINITY;
        }
        // `--set eval.interval_steps=N` on resume: the schedule follows the new interval from
        // the checkpoint on (the old one's next evaluation may be far away, or long past).
        let interval = ck
            .meta
            .config
            .pointer("/eval/interval_steps")
            .and_then(serde_json::Value::as_u64);
        if interval != Some(cfg.eval.interval_steps) {
            state.eval.next_eval = ck.meta.steps + cfg.eval.interval_steps;
        }
        remove_partial_writes(dir)?;
        // What the interrupted process logged after this checkpoint is logged again now.
        truncate_after(&dir.join("tb"), ck.meta.steps)?;
        (agent, state)
    } else {
        let agent = ChosenLearner::new(cfg, &probe)?;
        (
            agent,
            ResumePoint {
                segment: 0,
                eval: EvalState::first(cfg.eval.interval_steps),
            },
        )
    };
    // No output name may be taken by something that is not a file; the TensorBoard logger
    // (which proves its directory writable) comes before the configuration is written.
    for name in [
        "config.toml",
        "summary.json",
        "latest.safetensors",
        "best.safetensors",
    ] {
        let p = dir.join(name);
        if p.exists() && !p.is_file() {
            bail!(
                "{} exists and is not a file: the run cannot write it",
                p.display()
            );
        }
    }
    let mut tb = TensorBoard::new(&dir.join("tb"))?;
    write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())
        .with_context(|| format!("writing {}", dir.join("config.toml").display()))?;
    let config_json = serde_json::to_value(cfg)?;
    let eval_seed = |i| EVAL_SEED_OFFSET + cfg.seed * 10_000 + i;
    let held = cfg.eval.episodes as u64;
    let eval_seeds: Vec<u64> = (0..held).map(eval_seed).collect();
    // The `track` episodes take the seeds after the held-position ones.
    let track_seeds: Vec<u64> = (held..held + cfg.eval.track_episodes as u64)
        .map(eval_seed)
        .collect();
    let loop_config = probe.loop_config();
    let mut evaluation = EvalCallback::new(
        cfg.eval.interval_steps,
        |agent: &ChosenLearner| -> Result<Evaluated, CallbackError> {
            let policy = agent.policy();
            let results = run_episodes(&make, &policy, &eval_seeds).map_err(boxed)?;
            let track = if track_seeds.is_empty() {
                None
            } else {
                let results = run_scenario(&make, &policy, &track_seeds, Some(Scenario::Track))
                    .map_err(boxed)?;
                Some(EvalSummary::of(&results))
            };
            Ok(Evaluated {
                summary: EvalSummary::of(&results),
                track,
                by_return: !cfg.env.is_robot(),
            })
        },
        |agent: &ChosenLearner, req: SaveRequest<'_>| -> Result<(), CallbackError> {
            let state = ResumePoint {
                segment: req.segment,
                eval: *req.state,
            };
            let mut ck: Checkpoint = agent.to_checkpoint(
                cfg.env.as_str(),
                max_return,
                config_json.clone(),
                serde_json::to_value(state)?,
            );
            ck.meta.loop_config = loop_config;
            let path = dir.join(format!("{}.safetensors", req.name));
            ck.save(&path)
                .with_context(|| format!("saving checkpoint {}", path.display()))
                .map_err(boxed)?;
            // `latest` is saved after every evaluation: its copy keeps this one.
            if cfg.eval.keep_checkpoints && req.name == "latest" {
                let kept = dir.join(kept_checkpoint_name(ck.meta.steps));
                ck.save(&kept)
                    .with_context(|| format!("saving checkpoint {}", kept.display()))
                    .map_err(boxed)?;
            }
            Ok(())
        },
    )
    .evaluating_from(cfg.eval.start_steps(cfg.steps))
    .resumed(state.eval);
    let mut interrupt = StopOnInterrupt::install();
    let mut progress = ProgressBar::new(opts.quiet);
    let mut threshold = cfg.target_return.map(StopOnReturnThreshold::new);
    let start_steps = agent.steps();
    let outcome = {
        let mut callbacks: Vec<&mut (dyn Callback<ChosenLearner> + Send)> =
            vec![&mut interrupt, &mut tb, &mut evaluation, &mut progress];
        if let Some(t) = threshold.as_mut() {
            callbacks.push(t);
        }
        let log_interval = match cfg.agent {
            AgentConfig::A2c(_) => epersist_agent::learn::DEFAULT_LOG_INTERVAL,
            AgentConfig::Ppo(_) => epersist_agent::ppo::LOG_INTERVAL,
        };
        let options = LearnOptions::new(cfg.steps, cfg.seed)
            .resume_at(state.segment)
            .log_interval(log_interval);
        learn(&mut agent, &mut envs, options, &mut callbacks).map_err(|e| match e {
            AgentError::Callback(e) => anyhow::anyhow!(e),
            e => anyhow::Error::new(e).context(
                "training stopped; the checkpoints on disk are from the last good evaluation",
            ),
        })?
    };
    let eval_s = evaluation.seconds();
    let best_return = evaluation.state().best_return;
    let final_eval = evaluation
        .final_evaluation()
        .map(|e| e.summary)
        .context("the run ended without its final evaluation")?;
    let wall = outcome.wall_s;
    let summary = Summary {
        env: cfg.env.as_str().into(),
        seed: cfg.seed,
        steps: agent.steps(),
        episodes: agent.episodes(),
        updates: agent.updates(),
        wall_s: wall,
        steps_per_s: (agent.steps() - start_steps) as f64 / wall.max(1e-9),
        eval_s,
        train_steps_per_s: (agent.steps() - start_steps) as f64 / (wall - eval_s).max(1e-9),
        target_reached: threshold.is_some_and(|t| t.reached()),
        interrupted: interrupt.interrupted(),
        signal: interrupt.signal(),
        last20_mean_return: agent.recent_mean_return(),
        best_eval_return: best_return.unwrap_or(final_eval.mean_return),
        final_eval_return: final_eval.mean_return,
        final_success_rate: final_eval.success_rate,
        max_return,
        run_dir: dir.to_path_buf(),
    };
    let json = serde_json::to_string_pretty(&summary)?;
    write_atomic(&dir.join("summary.json"), json.as_bytes())
        .with_context(|| format!("writing {}", dir.join("summary.json").display()))?;
    Ok(summary)
}

/// The file name `eval.keep_checkpoints` keeps the evaluation at `steps` under: zero-padded,
/// so that a directory listing is in training order.
pub fn kept_checkpoint_name(steps: u64) -> String {
    format!("eval-{steps:09}.safetensors")
}

/// An anyhow error as a callback's error, its whole chain in the message.
fn boxed(e: anyhow::Error) -> CallbackError {
    format!("{e:#}").into()
}

/// A periodic evaluation as `best` selects it: by the mean return for CartPole (the learner's
/// benchmark), by the control score for the robots ([`EvalSummary::control_score`]: upright,
/// then the comparison metrics), with the speed error of the `track` episodes when there are
/// some.
#[derive(Debug, Clone, Copy)]
struct Evaluated {
    summary: EvalSummary,
    /// The `eval.track_episodes` episodes of the speed profile, if any.
    track: Option<EvalSummary>,
    /// Chosen by the mean return (not the robot's control score).
    by_return: bool,
}

impl Scored for Evaluated {
    fn score(&self) -> f64 {
        if self.by_return {
            self.summary.mean_return
        } else {
            let Some(t) = &self.track else {
                return self.summary.control_score;
            };
            // Upright over all the episodes, each counting alike, then the held-position
            // episodes' cost and the speed error. Not the track episodes' own cost: a robot that
            // follows the speed steps leans with each, so by the pitch band it settles late.
            let (main, track) = (self.summary.episodes as f64, t.episodes as f64);
            let upright =
                (main * self.summary.success_rate + track * t.success_rate) / (main + track);
            let cost = 1000.0 * self.summary.success_rate - self.summary.control_score;
            let speed = t.speed_rms_error_mps.unwrap_or(0.0) / score_scale::SPEED_ERROR_MPS;
            1000.0 * upright - cost - speed
        }
    }
    fn mean_return(&self) -> f64 {
        self.summary.mean_return
    }
    fn record(&self, ctx: &mut LoopContext) {
        ctx.record("eval/return", self.summary.mean_return);
        ctx.record("eval/success_rate", self.summary.success_rate);
        ctx.record("eval/drift_m", self.summary.mean_drift_m);
        if let Some(t) = &self.track {
            ctx.record("eval/track_success_rate", t.success_rate);
            if let Some(e) = t.speed_rms_error_mps {
                ctx.record("eval/track_speed_error_mps", e);
            }
        }
    }
}

/// The summary as the paper's Table 3 lays it out.
pub fn print_summary(s: &Summary) {
    let opt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
    println!("Training summary ({}, seed {})", s.env, s.seed);
    println!("  trained episodes              {}", s.episodes);
    println!("  trained steps                 {}", s.steps);
    println!(
        "  total training time           {:.2} s ({:.0} steps/s; {:.2} s of it evaluating)",
        s.wall_s, s.steps_per_s, s.eval_s
    );
    println!(
        "  rollout + update throughput   {:.0} env steps/s",
        s.train_steps_per_s
    );
    println!(
        "  maximum possible return       {}",
        opt(s.max_return.map(f64::from))
    );
    println!("  best evaluation return        {:.2}", s.best_eval_return);
    println!(
        "  final evaluation return       {:.2} (success {:.0} %)",
        s.final_eval_return,
        100.0 * s.final_success_rate
    );
    println!(
        "  last-20 training return       {}",
        opt(s.last20_mean_return)
    );
    println!("  target reached                {}", s.target_reached);
    if s.interrupted {
        let by = if s.signal == Some(epersist_agent::callbacks::SIGTERM) {
            "SIGTERM"
        } else {
            "Ctrl-C"
        };
        println!("  interrupted ({by:<7})       latest.safetensors holds the state at the stop");
    }
    println!("  run directory                 {}", s.run_dir.display());
}

/// Refuses a resume that cannot continue the run in `ck` as configured: a budget below the steps
/// already done, or another environment, network or firmware loop (`loop_now`, the one the
/// configuration builds; a resumed run keeps them, so the configuration must say the same).
fn check_resume(
    ck: &Checkpoint,
    cfg: &TrainConfig,
    loop_now: Option<&epersist_firmware::LoopConfig>,
    path: &Path,
) -> anyhow::Result<()> {
    if cfg.steps <= ck.meta.steps {
        bail!(
            "{}: the run has done {} steps, at or past the budget asked for (steps = {}); give a larger --steps to continue it",
            path.display(),
            ck.meta.steps,
            cfg.steps
        );
    }
    let learner = ck.meta.learner.as_ref().map_or("a2c", |l| l.kind.as_str());
    if learner != cfg.agent.algo().as_str() {
        bail!(
            "{}: the run trains with `{learner}`, the configuration asks for algo = `{}`; a resumed run keeps its learner",
            path.display(),
            cfg.agent.algo().as_str()
        );
    }
    if ck.meta.env.name != cfg.env.as_str() {
        bail!(
            "{}: the run trains on `{}`, the configuration asks for `{}`; a resumed run keeps its environment",
            path.display(),
            ck.meta.env.name,
            cfg.env.as_str()
        );
    }
    let shared = cfg.agent.actor_critic();
    if ck.meta.obs_norm.is_some() != shared.normalize_obs {
        bail!(
            "{}: the run's policy was trained with agent.normalize_obs = {}; a resumed run keeps it",
            path.display(),
            ck.meta.obs_norm.is_some()
        );
    }
    let net = &ck.meta.network;
    if net.actor_hidden != shared.hidden
        || net.critic_hidden != shared.critic_widths()
        || net.activation != shared.activation
    {
        bail!(
            "{}: the run's network is actor {:?}, critic {:?}, {:?} but the configuration asks for agent.hidden = {:?}, critic {:?}, agent.activation = {:?}; a resumed run keeps its network (start a new run to change it)",
            path.display(),
            net.actor_hidden,
            net.critic_hidden,
            net.activation,
            shared.hidden,
            shared.critic_widths(),
            shared.activation
        );
    }
    if let (Some(was), Some(now)) = (ck.meta.loop_config.as_ref(), loop_now)
        && was != now
    {
        bail!(
            "{}: the run's firmware loop (its speed estimator, dead-zone compensation, timing or gains) differs from the one the configuration builds; a resumed run keeps its loop (start a new run to change it)",
            path.display()
        );
    }
    Ok(())
}

/// Removes the partial files an interrupted atomic write can leave (`.<name>.tmp…`), so a
/// resumed run starts from a clean directory.
fn remove_partial_writes(dir: &Path) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if epersist_checkpoint::atomic::is_partial_write(&name) {
            std::fs::remove_file(entry.path()).with_context(|| {
                format!("removing the partial write {}", entry.path().display())
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(episodes: usize, success_rate: f64, cost: f64, speed: Option<f64>) -> EvalSummary {
        EvalSummary {
            episodes,
            mean_return: 0.0,
            success_rate,
            mean_len: 0.0,
            mean_drift_m: 0.0,
            max_drift_m: 0.0,
            speed_rms_error_mps: speed,
            control_score: 1000.0 * success_rate - cost,
        }
    }

    fn scored(track: Option<EvalSummary>) -> f64 {
        Evaluated {
            summary: summary(50, 1.0, 2.0, None),
            track,
            by_return: false,
        }
        .score()
    }

    #[test]
    fn track_episodes_make_best_prefer_the_closer_speed_following() {
        // Without them, the held-position episodes' control score alone.
        assert_eq!(scored(None), 998.0);
        // The speed error over its scale joins the cost; the track episodes' own cost (their
        // late settling while leaning into each speed step) does not.
        let close = scored(Some(summary(10, 1.0, 50.0, Some(0.015))));
        let loose = scored(Some(summary(10, 1.0, 5.0, Some(0.026))));
        assert!((close - (998.0 - 0.3)).abs() < 1e-9, "{close}");
        assert!(close > loose, "{close} vs {loose}");
        // Upright still comes first: one fall in the 60 episodes outweighs any speed error.
        let fell = scored(Some(summary(10, 0.9, 0.0, Some(0.0))));
        assert!(fell < loose - 10.0, "{fell} vs {loose}");
    }
}
