//! `epersist train`: the A2C training loop with evaluation, checkpoints and a summary.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, bail};
use epersist_agent::a2c::A2c;
use epersist_checkpoint::Checkpoint;
use epersist_checkpoint::atomic::write_atomic;
use epersist_env::VecEnv;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::Serialize;

use crate::config::{EVAL_SEED_OFFSET, TrainConfig};
use crate::envs::{SimEnv, WithEnv, with_env};
use crate::episodes::{EvalSummary, run_episodes};
use crate::logger::TbLogger;
use crate::run_lock::{LOCK_NAME, RunLock};

/// Set by Ctrl-C; the loop stops at the next update and saves `latest`.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Updates between TensorBoard records.
const LOG_EVERY_UPDATES: u64 = 20;

/// Routes Ctrl-C to [`INTERRUPTED`] (once per process; a second install is a no-op).
fn install_interrupt_handler() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        // If another handler owns SIGINT (an embedding program), Ctrl-C keeps its default effect.
        let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    });
}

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

/// What the trainer keeps in a checkpoint's `state.trainer` to continue a run.
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize)]
struct TrainerState {
    /// The segment the next rollout starts (environments are reset at each segment's start).
    segment: u64,
    /// Step count of the next periodic evaluation.
    next_eval: u64,
    /// Best selection score so far ([`selection_score`]).
    best: f64,
    /// The `best` checkpoint's evaluation return (absent in runs from before the control score,
    /// whose `best` was a return: such a run starts its selection afresh when resumed).
    #[serde(default)]
    best_return: Option<f64>,
}

/// What `best` maximises: the mean return for CartPole (the learner's benchmark), the control
/// score for the robots ([`EvalSummary::control_score`]: upright, then the comparison metrics).
fn selection_score(cfg: &TrainConfig, e: &EvalSummary) -> f64 {
    match cfg.env {
        crate::config::EnvName::Cartpole => e.mean_return,
        _ => e.control_score,
    }
}

/// Seed of segment `k`'s environment reset (segment 0 is the run seed itself).
fn segment_seed(seed: u64, segment: u64) -> u64 {
    if segment == 0 {
        seed
    } else {
        // SplitMix64 of (seed, segment): far from the `seed + i` training and eval seeds.
        let mut z = seed ^ segment.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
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
    /// Wall time of training, seconds.
    pub wall_s: f64,
    /// Environment steps of this invocation per second of its wall time, evaluations included.
    pub steps_per_s: f64,
    /// Seconds spent in periodic evaluations.
    pub eval_s: f64,
    /// Environment steps per second of rollout and update alone (wall time minus evaluations).
    pub train_steps_per_s: f64,
    /// Whether `target_return` was reached (false when none was set).
    pub target_reached: bool,
    /// Stopped early by Ctrl-C (`latest` holds the state at the stop).
    pub interrupted: bool,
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
        bail!(
            "{} is not empty (it holds `{name}`): a new run goes to a new or empty directory so nothing there is overwritten; choose another --out, or --resume {} to continue a run",
            dir.display(),
            dir.display()
        );
    }
    Ok(())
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
    // each would wake the pool (README "Where the CartPole time went": 370 → 270 µs an update).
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
    let (mut agent, mut state) = if opts.resume {
        let path = dir.join("latest.safetensors");
        let ck = crate::checkpoint::load(&path).context("resuming")?;
        check_resume(&ck, cfg, probe.loop_config().as_ref(), &path)?;
        let agent = A2c::from_checkpoint(&ck, &probe, cfg.envs)
            .with_context(|| format!("resuming from {}", path.display()))?;
        let mut state: TrainerState = serde_json::from_value(ck.meta.state["trainer"].clone())
            .with_context(|| format!("{}: no trainer state to resume from", path.display()))?;
        if state.best_return.is_none() {
            state.best = f64::NEG_INFINITY;
        }
        remove_partial_writes(dir)?;
        // What the interrupted process logged after this checkpoint is logged again now.
        crate::logger::truncate_after(&dir.join("tb"), ck.meta.steps)?;
        (agent, state)
    } else {
        let agent = A2c::new(cfg.agent.clone(), &probe, cfg.envs, cfg.seed)?;
        (
            agent,
            TrainerState {
                segment: 0,
                next_eval: cfg.eval.interval_steps,
                best: f64::NEG_INFINITY,
                best_return: None,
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
    let mut tb = TbLogger::new(&dir.join("tb"))?;
    write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())
        .with_context(|| format!("writing {}", dir.join("config.toml").display()))?;
    install_interrupt_handler();
    INTERRUPTED.store(false, Ordering::SeqCst);
    agent.set_planned_steps(cfg.steps);
    // Environments restart at each segment (after every periodic checkpoint), so a resumed run
    // rebuilds exactly the environment state an uninterrupted one has; the cut episodes end
    // like a time limit, bootstrapped from the critic.
    let mut reset_pending = true;
    let config_json = serde_json::to_value(cfg)?;
    let eval_seeds: Vec<u64> = (0..cfg.eval.episodes as u64)
        .map(|i| EVAL_SEED_OFFSET + cfg.seed * 10_000 + i)
        .collect();

    let bar = if opts.quiet {
        ProgressBar::with_draw_target(Some(cfg.steps), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(cfg.steps)
    };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps  {per_sec}  ETA {eta}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );

    let loop_config = probe.loop_config();
    let save = |agent: &A2c, state: &TrainerState, name: &str| -> anyhow::Result<()> {
        let mut ck: Checkpoint = agent.to_checkpoint(
            cfg.env.as_str(),
            max_return,
            config_json.clone(),
            serde_json::to_value(state)?,
        );
        ck.meta.loop_config = loop_config;
        let path = dir.join(format!("{name}.safetensors"));
        ck.save(&path)
            .with_context(|| format!("saving checkpoint {}", path.display()))
    };
    let evaluate = |agent: &A2c| -> anyhow::Result<EvalSummary> {
        Ok(EvalSummary::of(&run_episodes(
            &make,
            &agent.policy(),
            &eval_seeds,
        )?))
    };

    let t0 = Instant::now();
    let mut last_eval: Option<(u64, EvalSummary)> = None;
    let mut target_reached = false;
    let mut interrupted = false;
    let mut eval_s = 0.0;
    let start_steps = agent.steps();
    let (mut last_log_t, mut last_log_steps) = (Instant::now(), start_steps);
    while agent.steps() < cfg.steps {
        if INTERRUPTED.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        if reset_pending {
            agent.start(&mut envs, segment_seed(cfg.seed, state.segment))?;
            reset_pending = false;
        }
        agent.collect(&mut envs)?;
        let stats = agent.update().context(
            "training stopped; the checkpoints on disk are from the last good evaluation",
        )?;
        let step = agent.steps();
        if agent.updates() % LOG_EVERY_UPDATES == 0 {
            let now = Instant::now();
            let secs = now.duration_since(last_log_t).as_secs_f64().max(1e-9);
            let rate = (step - last_log_steps) as f64 / secs;
            (last_log_t, last_log_steps) = (now, step);
            if let Some(r) = agent.recent_mean_return() {
                tb.scalar("rollout/ep_return", r, step);
            }
            tb.scalar("train/policy_loss", f64::from(stats.policy_loss), step);
            tb.scalar("train/value_loss", f64::from(stats.value_loss), step);
            tb.scalar("train/entropy", f64::from(stats.entropy), step);
            tb.scalar(
                "train/explained_variance",
                f64::from(stats.explained_variance),
                step,
            );
            tb.scalar("train/grad_norm", f64::from(stats.grad_norm), step);
            tb.scalar("train/lr", f64::from(stats.learning_rate), step);
            tb.scalar("time/steps_per_s", rate, step);
        }
        if step >= state.next_eval {
            state.next_eval += cfg.eval.interval_steps;
            state.segment += 1;
            reset_pending = true;
            let te = Instant::now();
            let e = evaluate(&agent)?;
            eval_s += te.elapsed().as_secs_f64();
            last_eval = Some((agent.steps(), e));
            tb.scalar("eval/return", e.mean_return, step);
            tb.scalar("eval/success_rate", e.success_rate, step);
            tb.scalar("eval/drift_m", e.mean_drift_m, step);
            tb.flush();
            let score = selection_score(cfg, &e);
            if score > state.best {
                state.best = score;
                state.best_return = Some(e.mean_return);
                save(&agent, &state, "best")?;
            }
            save(&agent, &state, "latest")?;
        }
        bar.set_position(agent.steps().min(cfg.steps));
        if let Some(r) = agent.recent_mean_return() {
            bar.set_message(format!("last-20 return {r:.1}"));
            if cfg.target_return.is_some_and(|t| r >= t) {
                target_reached = true;
                break;
            }
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // A periodic evaluation at the very last step is the final one: not evaluated (or logged)
    // twice.
    let final_eval = match last_eval {
        Some((at, e)) if at == agent.steps() => e,
        _ => {
            let e = evaluate(&agent)?;
            tb.scalar("eval/return", e.mean_return, agent.steps());
            tb.scalar("eval/success_rate", e.success_rate, agent.steps());
            tb.flush();
            e
        }
    };
    let score = selection_score(cfg, &final_eval);
    if score > state.best {
        state.best = score;
        state.best_return = Some(final_eval.mean_return);
        save(&agent, &state, "best")?;
    }
    save(&agent, &state, "latest")?;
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
        target_reached,
        interrupted,
        last20_mean_return: agent.recent_mean_return(),
        best_eval_return: state.best_return.unwrap_or(final_eval.mean_return),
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
        println!("  interrupted (Ctrl-C)          latest.safetensors holds the state at the stop");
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
    if ck.meta.env.name != cfg.env.as_str() {
        bail!(
            "{}: the run trains on `{}`, the configuration asks for `{}`; a resumed run keeps its environment",
            path.display(),
            ck.meta.env.name,
            cfg.env.as_str()
        );
    }
    if ck.meta.obs_norm.is_some() != cfg.agent.normalize_obs {
        bail!(
            "{}: the run's policy was trained with agent.normalize_obs = {}; a resumed run keeps it",
            path.display(),
            ck.meta.obs_norm.is_some()
        );
    }
    let net = &ck.meta.network;
    if net.actor_hidden != cfg.agent.hidden
        || net.critic_hidden != cfg.agent.critic_widths()
        || net.activation != cfg.agent.activation
    {
        bail!(
            "{}: the run's network is actor {:?}, critic {:?}, {:?} but the configuration asks for agent.hidden = {:?}, critic {:?}, agent.activation = {:?}; a resumed run keeps its network (start a new run to change it)",
            path.display(),
            net.actor_hidden,
            net.critic_hidden,
            net.activation,
            cfg.agent.hidden,
            cfg.agent.critic_widths(),
            cfg.agent.activation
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
