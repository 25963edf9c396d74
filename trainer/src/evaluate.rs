//! `epersist eval`: controllers on the same fresh, seeded, randomised episodes.

use std::path::PathBuf;

use anyhow::{Context, bail};
use epersist_env::Env;
use epersist_export::{Checkpoint, Policy};
use serde::Serialize;

use crate::config::TrainConfig;
use crate::envs::{WithEnv, with_env};
use crate::eval::{EpisodeResult, EvalSummary, run_episodes};

/// Evaluation seeds start here (plus `seed·10000`), disjoint from training seeds (`seed + i`) and
/// from the seeds that selected the `best` checkpoint ([`crate::config::EVAL_SEED_OFFSET`]).
pub const FRESH_SEED_OFFSET: u64 = 2_000_000;

/// Arguments of `epersist eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// A checkpoint file (repeatable); all run on the same episodes.
    #[arg(long = "controller", required = true)]
    pub controllers: Vec<PathBuf>,
    /// Episodes per controller.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub episodes: u32,
    /// Seed of the episode set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episode length in seconds (robot envs; default: the training config's).
    #[arg(long)]
    pub duration: Option<f32>,
    /// Print one JSON object on the last line.
    #[arg(long)]
    pub json: bool,
}

/// Deterministic episodes of one policy, and the environment's largest possible return.
struct Episodes<'a> {
    policy: &'a Policy,
    seeds: &'a [u64],
}

impl WithEnv for Episodes<'_> {
    type Output = (Vec<EpisodeResult>, Option<f64>);
    fn run<E: Env + Clone, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Self::Output> {
        let max = make().max_episode_return().map(f64::from);
        Ok((run_episodes(make, self.policy, self.seeds)?, max))
    }
}

/// One controller's results.
#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    /// The controller as given on the command line.
    pub name: String,
    /// Fraction of episodes upright to the end.
    pub success_rate: f64,
    /// Mean episode return.
    pub mean_return: f64,
    /// Largest possible episode return.
    pub max_return: Option<f64>,
    /// `mean_return / max_return`.
    pub normalized_score: Option<f64>,
    /// Mean distance from the start at the episode end, m.
    pub drift_m: f64,
    /// Largest distance from the start at an episode end, m.
    pub max_drift_m: f64,
    /// Mean episode length in steps.
    pub mean_len: f64,
}

/// The whole evaluation, as printed with `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Episodes per controller.
    pub episodes: u32,
    /// The seed of the episode set.
    pub seed: u64,
    /// Per controller.
    pub controllers: Vec<ControllerReport>,
}

/// Runs the evaluation and prints the table (and the JSON line with `--json`).
pub fn eval(args: &EvalArgs) -> anyhow::Result<EvalReport> {
    let seeds: Vec<u64> = (0..u64::from(args.episodes))
        .map(|i| FRESH_SEED_OFFSET + args.seed * 10_000 + i)
        .collect();
    let mut reports = Vec::new();
    let mut first_env: Option<(String, usize)> = None;
    for path in &args.controllers {
        let ck = Checkpoint::load(path).context("loading controller")?;
        let mut cfg: TrainConfig = serde_json::from_value(ck.meta.config.clone()).with_context(|| {
            format!("{}: the checkpoint carries no usable training config, so its environment cannot be rebuilt", path.display())
        })?;
        let key = (ck.meta.env.name.clone(), ck.meta.env.obs_dim);
        match &first_env {
            None => first_env = Some(key),
            Some(k) if *k != key => bail!(
                "{} was trained on `{}` ({} observations) but the first controller on `{}` ({}); compare controllers of one environment",
                path.display(),
                key.0,
                key.1,
                k.0,
                k.1
            ),
            Some(_) => {}
        }
        if let Some(d) = args.duration {
            cfg.sim.episode_seconds = d;
        }
        cfg.validate()
            .with_context(|| format!("{}: --duration", path.display()))?;
        let policy =
            Policy::from_checkpoint(&ck).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let (results, max_return) = with_env(
            cfg.env,
            &cfg.sim,
            Episodes {
                policy: &policy,
                seeds: &seeds,
            },
        )?;
        let s = EvalSummary::of(&results);
        reports.push(ControllerReport {
            name: path.display().to_string(),
            success_rate: s.success_rate,
            mean_return: s.mean_return,
            max_return,
            normalized_score: max_return.map(|m| s.mean_return / m),
            drift_m: s.mean_drift_m,
            max_drift_m: s.max_drift_m,
            mean_len: s.mean_len,
        });
    }
    let report = EvalReport {
        episodes: args.episodes,
        seed: args.seed,
        controllers: reports,
    };
    println!(
        "{:<40} {:>8} {:>10} {:>8} {:>9} {:>9}",
        "controller", "success", "return", "score", "drift m", "max m"
    );
    for c in &report.controllers {
        println!(
            "{:<40} {:>7.1}% {:>10.2} {:>8.3} {:>9.3} {:>9.3}",
            c.name,
            100.0 * c.success_rate,
            c.mean_return,
            c.normalized_score.unwrap_or(f64::NAN),
            c.drift_m,
            c.max_drift_m
        );
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report)
}
