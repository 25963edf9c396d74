//! Periodic evaluation that keeps the best and the latest policy (SB3's `EvalCallback` with
//! `best_model_save_path`), by a score the caller chooses.

use std::path::PathBuf;
use std::time::Instant;

use epersist_env::Env;
use serde::{Deserialize, Serialize};

use super::{Callback, CallbackError, Flow, LoopContext};
use crate::a2c::UpdateStats;
use crate::evaluation::{Evaluation, evaluate_policy};
use crate::learner::Learner;

/// An evaluation's result as [`EvalCallback`] ranks and logs it.
pub trait Scored {
    /// What `best` maximises (the mean return for a generic environment; the robot recipe's
    /// control score for the robot).
    fn score(&self) -> f64;
    /// The evaluation's mean return.
    fn mean_return(&self) -> f64;
    /// Records the evaluation's scalars (`eval/return`, …) for the loggers.
    fn record(&self, ctx: &mut LoopContext);
}

/// A generic environment's evaluation ranks by its mean return and logs `eval/return`,
/// `eval/return_std` and `eval/ep_length`.
impl Scored for Evaluation {
    /// The mean return.
    fn score(&self) -> f64 {
        self.mean_return
    }
    fn mean_return(&self) -> f64 {
        self.mean_return
    }
    fn record(&self, ctx: &mut LoopContext) {
        ctx.record("eval/return", self.mean_return);
        ctx.record("eval/return_std", self.std_return);
        ctx.record("eval/ep_length", self.mean_len);
    }
}

/// Where the evaluation schedule and the selection stand: what a checkpoint keeps so a resumed
/// run evaluates at the same steps and compares against the same best.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalState {
    /// Step count of the next periodic evaluation.
    pub next_eval: u64,
    /// Best score so far (−∞ before the first evaluation; JSON writes a non-finite number as
    /// `null`, read back as −∞).
    #[serde(deserialize_with = "null_as_neg_inf")]
    pub best: f64,
    /// The `best` checkpoint's mean evaluation return (absent in files from before it was kept).
    #[serde(default)]
    pub best_return: Option<f64>,
}

impl EvalState {
    /// A fresh schedule: the first evaluation after `interval` steps, no best yet.
    pub fn first(interval: u64) -> Self {
        Self {
            next_eval: interval,
            best: f64::NEG_INFINITY,
            best_return: None,
        }
    }
}

/// Reads a score that JSON may hold as `null` (a non-finite number): `null` is −∞, no score.
pub fn null_as_neg_inf<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NEG_INFINITY))
}

/// Where a run saved by [`EvalCallback::in_dir`] stands: the loop's segment and the evaluation
/// schedule, from the checkpoint's `state.trainer` (the same layout `epersist train` writes), so
/// a run goes on with `LearnOptions::resume_at(segment)` and [`EvalCallback::resumed`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResumePoint {
    /// The segment the next rollout starts.
    pub segment: u64,
    /// The evaluation schedule and selection.
    #[serde(flatten)]
    pub eval: EvalState,
}

impl ResumePoint {
    /// The resume point a checkpoint records, if it records one.
    pub fn of(ck: &epersist_checkpoint::Checkpoint) -> Option<Self> {
        serde_json::from_value(ck.meta.state.get("trainer")?.clone()).ok()
    }
}

/// What [`EvalCallback`] asks its saver to write.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SaveRequest<'a> {
    /// `"best"` (a new best score) or `"latest"` (at every scheduled evaluation point).
    pub name: &'static str,
    /// The schedule and selection after this evaluation, to store for a resume.
    pub state: &'a EvalState,
    /// The loop's segment after this evaluation (the environments restart with it), to store
    /// for a resume.
    pub segment: u64,
}

/// How an evaluation is made from the learner.
type Evaluate<'a, L, R> = Box<dyn FnMut(&L) -> Result<R, CallbackError> + Send + 'a>;
/// How a checkpoint is saved.
type Save<'a, L> = Box<dyn FnMut(&L, SaveRequest<'_>) -> Result<(), CallbackError> + Send + 'a>;

/// Every `interval` steps: restarts the training environments at a new segment, evaluates
/// the learner, records the evaluation, saves `best` when its score beats every earlier one and
/// `latest` always. At the end of training, evaluates once more (unless the last periodic
/// evaluation was at the final step) and saves the same way, so `latest` holds the final
/// learner however the run ended.
///
/// The restart is what makes the saved checkpoints resume bit for bit. Its cost: the training
/// episodes running at an evaluation are cut. The learner bootstraps them from its critic, as at
/// a time limit, but they never finish, so `on_episode_end` and `episodes()` do not count them.
///
/// With [`EvalCallback::evaluating_from`], the scheduled points before a step count restart the
/// environments and save `latest` but do not evaluate: training runs exactly as with every
/// evaluation, and `best` is chosen among the later ones.
pub struct EvalCallback<'a, L, R> {
    interval: u64,
    start: u64,
    evaluate: Evaluate<'a, L, R>,
    save: Save<'a, L>,
    state: EvalState,
    last: Option<(u64, R)>,
    final_eval: Option<R>,
    seconds: f64,
}

impl<L, R> std::fmt::Debug for EvalCallback<'_, L, R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EvalCallback")
            .field("interval", &self.interval)
            .field("start", &self.start)
            .field("state", &self.state)
            .field("seconds", &self.seconds)
            .finish_non_exhaustive()
    }
}

impl<'a, L, R: Scored + Clone> EvalCallback<'a, L, R> {
    /// Evaluates with `evaluate` every `interval` steps and saves with `save`.
    pub fn new(
        interval: u64,
        evaluate: impl FnMut(&L) -> Result<R, CallbackError> + Send + 'a,
        save: impl FnMut(&L, SaveRequest<'_>) -> Result<(), CallbackError> + Send + 'a,
    ) -> Self {
        Self {
            interval: interval.max(1),
            start: 0,
            evaluate: Box::new(evaluate),
            save: Box::new(save),
            state: EvalState::first(interval.max(1)),
            last: None,
            final_eval: None,
            seconds: 0.0,
        }
    }

    /// Evaluates only at the scheduled points from `steps` on; the earlier ones restart the
    /// environments and save `latest` alone (0, the default: every point evaluates). For a
    /// recipe whose early checkpoints are never its best, this is the time of those evaluations
    /// saved without changing what training does.
    ///
    /// ```
    /// use epersist_agent::{a2c::A2c, callbacks::EvalCallback, config::A2cConfig};
    /// use epersist_env::{CartPole, VecEnv};
    ///
    /// let dir = std::env::temp_dir().join(format!("eval-from-doc-{}", std::process::id()));
    /// let mut envs = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
    /// let mut agent = A2c::new(A2cConfig::default(), &CartPole::new(), 4, 0).unwrap();
    /// let mut eval = EvalCallback::in_dir(&dir, 500, CartPole::new, 5, 10_000).evaluating_from(1_000);
    /// agent.learn(&mut envs, 1_500, 0, &mut [&mut eval]).unwrap();
    /// // Evaluated at 1,000 and 1,500 steps only: `best` is one of those two.
    /// let best = epersist_checkpoint::Checkpoint::load(&dir.join("best.safetensors")).unwrap();
    /// assert!(best.meta.steps >= 1_000);
    /// # std::fs::remove_dir_all(&dir).unwrap();
    /// ```
    #[must_use]
    pub fn evaluating_from(mut self, steps: u64) -> Self {
        self.start = steps;
        self
    }

    /// Continues a schedule and selection a checkpoint saved.
    #[must_use]
    pub fn resumed(mut self, state: EvalState) -> Self {
        self.state = state;
        self
    }

    /// The schedule and selection now.
    pub fn state(&self) -> &EvalState {
        &self.state
    }

    /// The final evaluation, once training ended.
    pub fn final_evaluation(&self) -> Option<&R> {
        self.final_eval.as_ref()
    }

    /// Seconds spent evaluating.
    pub fn seconds(&self) -> f64 {
        self.seconds
    }

    fn evaluate(&mut self, learner: &L) -> Result<R, CallbackError> {
        let t = Instant::now();
        let e = (self.evaluate)(learner);
        self.seconds += t.elapsed().as_secs_f64();
        e
    }

    /// Saves `best` if `e` beats every earlier score, then `latest`.
    fn keep(&mut self, learner: &L, e: &R, segment: u64) -> Result<(), CallbackError> {
        let score = e.score();
        if score > self.state.best {
            self.state.best = score;
            self.state.best_return = Some(e.mean_return());
            let state = self.state;
            (self.save)(
                learner,
                SaveRequest {
                    name: "best",
                    state: &state,
                    segment,
                },
            )?;
        }
        self.save_latest(learner, segment)
    }

    fn save_latest(&mut self, learner: &L, segment: u64) -> Result<(), CallbackError> {
        let state = self.state;
        (self.save)(
            learner,
            SaveRequest {
                name: "latest",
                state: &state,
                segment,
            },
        )
    }
}

impl<'a, L: Learner> EvalCallback<'a, L, Evaluation> {
    /// Every `interval` steps, evaluates the learner's deterministic policy on `episodes` fresh
    /// environments from `make` (reset with seeds `seed`, `seed + 1`, …: keep them apart from
    /// the training seeds) by its mean return ([`evaluate_policy`]), and keeps
    /// `best.safetensors` and `latest.safetensors` in `dir` (created at the first save), each
    /// with its [`ResumePoint`].
    ///
    /// ```
    /// use epersist_agent::{a2c::A2c, callbacks::EvalCallback, config::A2cConfig};
    /// use epersist_env::{CartPole, VecEnv};
    ///
    /// let dir = std::env::temp_dir().join(format!("eval-in-dir-doc-{}", std::process::id()));
    /// let mut envs = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
    /// let mut agent = A2c::new(A2cConfig::default(), &CartPole::new(), 4, 0).unwrap();
    /// let mut eval = EvalCallback::in_dir(&dir, 500, CartPole::new, 5, 10_000);
    /// agent.learn(&mut envs, 1_000, 0, &mut [&mut eval]).unwrap();
    /// assert!(dir.join("best.safetensors").is_file() && dir.join("latest.safetensors").is_file());
    /// assert!(eval.final_evaluation().unwrap().mean_return >= 1.0);
    /// # std::fs::remove_dir_all(&dir).unwrap();
    /// ```
    pub fn in_dir<E: Env, F: Fn() -> E + Sync + Send + 'a>(
        dir: impl Into<PathBuf>,
        interval: u64,
        make: F,
        episodes: usize,
        seed: u64,
    ) -> Self {
        let dir = dir.into();
        Self::new(
            interval,
            move |learner: &L| Ok(evaluate_policy(&learner.policy(), &make, episodes, seed)?),
            move |learner: &L, req: SaveRequest<'_>| {
                let point = ResumePoint {
                    segment: req.segment,
                    eval: *req.state,
                };
                std::fs::create_dir_all(&dir)
                    .map_err(|e| format!("creating {}: {e}", dir.display()))?;
                Ok(learner.save_with_state(
                    &dir.join(format!("{}.safetensors", req.name)),
                    serde_json::to_value(point)?,
                )?)
            },
        )
    }
}

impl<L: Learner, R: Scored + Clone> Callback<L> for EvalCallback<'_, L, R> {
    fn on_rollout_end(
        &mut self,
        learner: &L,
        _stats: &UpdateStats,
        ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        if learner.steps() < self.state.next_eval {
            return Ok(Flow::Continue);
        }
        self.state.next_eval += self.interval;
        // The checkpoints below resume into a fresh segment, so the run restarts its
        // environments here too.
        ctx.restart_envs();
        if learner.steps() < self.start {
            return self
                .save_latest(learner, ctx.segment())
                .map(|()| Flow::Continue);
        }
        let e = self.evaluate(learner)?;
        e.record(ctx);
        self.keep(learner, &e, ctx.segment())?;
        self.last = Some((learner.steps(), e));
        Ok(Flow::Continue)
    }

    fn on_training_end(&mut self, learner: &L, ctx: &mut LoopContext) -> Result<(), CallbackError> {
        let e = match self.last.take() {
            Some((at, e)) if at == learner.steps() => e,
            _ => {
                let e = self.evaluate(learner)?;
                e.record(ctx);
                e
            }
        };
        self.keep(learner, &e, ctx.segment())?;
        self.final_eval = Some(e);
        Ok(())
    }
}
