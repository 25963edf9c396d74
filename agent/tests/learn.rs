//! The learner loop from code, as a library user drives it: callbacks are called at their
//! points, may stop the run or fail it with a message, evaluation keeps `best` and `latest`, and
//! a saved learner loads back and acts the same.

use std::path::PathBuf;

use epersist_agent::a2c::{A2c, AgentError, UpdateStats};
use epersist_agent::callbacks::{
    Callback, CallbackError, EvalCallback, Flow, LoopContext, ResumePoint, StopOnReturnThreshold,
    StopReason,
};
use epersist_agent::config::A2cConfig;
use epersist_agent::evaluation::evaluate_policy;
use epersist_agent::learn::{LearnOptions, learn};
use epersist_checkpoint::Checkpoint;
use epersist_env::{CartPole, EpisodeInfo, Pendulum, VecEnv};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("epersist-learn-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn cartpole(n: usize, seed: u64) -> (VecEnv<CartPole>, A2c) {
    let envs = VecEnv::from_fn(n, |_| CartPole::new()).unwrap();
    let agent = A2c::new(A2cConfig::default(), &CartPole::new(), n, seed).unwrap();
    (envs, agent)
}

/// Counts every call and can stop the run or fail it at a given rollout.
#[derive(Default)]
struct Recorder {
    starts: u32,
    rollout_starts: u32,
    rollout_ends: u32,
    episodes: u64,
    ends: u32,
    logged: Vec<String>,
    stop_after: Option<u32>,
    fail_after: Option<u32>,
}

impl Callback<A2c> for Recorder {
    fn on_training_start(&mut self, _: &A2c, _: &mut LoopContext) -> Result<(), CallbackError> {
        self.starts += 1;
        Ok(())
    }
    fn on_rollout_start(&mut self, _: &A2c, _: &mut LoopContext) -> Result<Flow, CallbackError> {
        self.rollout_starts += 1;
        Ok(Flow::Continue)
    }
    fn on_episode_end(&mut self, _: &A2c, _: &EpisodeInfo) {
        self.episodes += 1;
    }
    fn on_rollout_end(
        &mut self,
        _: &A2c,
        _: &UpdateStats,
        _: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        self.rollout_ends += 1;
        if self.fail_after == Some(self.rollout_ends) {
            return Err("the recorder's disk is full".into());
        }
        if self.stop_after == Some(self.rollout_ends) {
            return Ok(Flow::Stop(StopReason::Other("enough".into())));
        }
        Ok(Flow::Continue)
    }
    fn on_training_end(&mut self, _: &A2c, _: &mut LoopContext) -> Result<(), CallbackError> {
        self.ends += 1;
        Ok(())
    }
    fn on_log(&mut self, _: u64, records: &[(String, f64)]) -> Result<(), CallbackError> {
        self.logged.extend(records.iter().map(|(t, _)| t.clone()));
        Ok(())
    }
}

#[test]
fn every_callback_point_is_reached_and_the_budget_ends_the_run() {
    let (mut envs, mut agent) = cartpole(4, 0);
    let mut rec = Recorder::default();
    // 4 envs × 5 steps = 20 steps an update: 50 updates.
    let out = learn(
        &mut agent,
        &mut envs,
        LearnOptions::new(1_000, 0).log_interval(10),
        &mut [&mut rec],
    )
    .unwrap();
    assert_eq!(
        (out.steps, out.updates, out.stopped.clone()),
        (1_000, 50, None)
    );
    assert_eq!((rec.starts, rec.ends), (1, 1));
    assert_eq!((rec.rollout_starts, rec.rollout_ends), (50, 50));
    assert_eq!(rec.episodes, agent.episodes());
    assert!(rec.episodes > 0);
    // Five records of the training statistics, each with the losses.
    let losses = rec
        .logged
        .iter()
        .filter(|t| *t == "train/value_loss")
        .count();
    assert_eq!(losses, 5, "{:?}", rec.logged);
}

#[test]
fn a_callback_stops_the_run_and_its_reason_is_reported() {
    let (mut envs, mut agent) = cartpole(4, 0);
    let mut rec = Recorder {
        stop_after: Some(3),
        ..Recorder::default()
    };
    let out = agent.learn(&mut envs, 1_000, 0, &mut [&mut rec]).unwrap();
    assert_eq!(out.stopped, Some(StopReason::Other("enough".into())));
    assert_eq!((out.steps, out.updates), (60, 3));
    // The run still ends properly: the end callbacks run.
    assert_eq!(rec.ends, 1);
}

#[test]
fn a_failing_callback_ends_the_run_with_its_message() {
    let (mut envs, mut agent) = cartpole(4, 0);
    let mut rec = Recorder {
        fail_after: Some(2),
        ..Recorder::default()
    };
    let e = agent
        .learn(&mut envs, 1_000, 0, &mut [&mut rec])
        .unwrap_err();
    assert!(matches!(e, AgentError::Callback(_)), "{e:?}");
    assert_eq!(e.to_string(), "the recorder's disk is full");
    assert_eq!(agent.updates(), 2);
}

/// Restarts the environments after every `every` rollouts, remembering the segments.
struct Restarter {
    every: u32,
    n: u32,
    segments: Vec<u64>,
}

impl Callback<A2c> for Restarter {
    fn on_rollout_end(
        &mut self,
        _: &A2c,
        _: &UpdateStats,
        ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        self.n += 1;
        if self.n.is_multiple_of(self.every) {
            ctx.restart_envs();
            self.segments.push(ctx.segment());
        }
        Ok(Flow::Continue)
    }
}

fn restarter() -> Restarter {
    Restarter {
        every: 10,
        n: 0,
        segments: vec![],
    }
}

#[test]
fn a_run_resumed_at_a_segment_continues_as_the_uninterrupted_one() {
    let normalised = A2cConfig {
        normalize_obs: true,
        normalize_reward: true,
        ..A2cConfig::default()
    };
    for config in [A2cConfig::default(), normalised] {
        let fresh = || {
            let envs = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
            (
                envs,
                A2c::new(config.clone(), &CartPole::new(), 4, 3).unwrap(),
            )
        };
        // Uninterrupted: 40 updates with a restart every 10.
        let (mut envs, mut agent) = fresh();
        let mut r = restarter();
        learn(
            &mut agent,
            &mut envs,
            LearnOptions::new(800, 3),
            &mut [&mut r],
        )
        .unwrap();
        assert_eq!(r.segments, [1, 2, 3, 4]);

        // Stopped after 20 updates (at the start of segment 2), saved, loaded, resumed.
        let dir = tmp("resume");
        let path = dir.join("at-400.safetensors");
        let (mut envs2, mut first) = fresh();
        learn(
            &mut first,
            &mut envs2,
            LearnOptions::new(400, 3),
            &mut [&mut restarter()],
        )
        .unwrap();
        first.save(&path).unwrap();
        let mut resumed = A2c::load(&path, &CartPole::new(), 4).unwrap();
        let mut envs3 = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
        learn(
            &mut resumed,
            &mut envs3,
            LearnOptions::new(800, 3).resume_at(2),
            &mut [&mut restarter()],
        )
        .unwrap();
        assert_eq!(resumed.steps(), agent.steps());
        assert_eq!(resumed.params().values, agent.params().values);
        assert_eq!(resumed.normalizer(), agent.normalizer());
        assert_eq!(resumed.reward_normalizer(), agent.reward_normalizer());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn reward_normalisation_changes_the_learning_not_the_reported_returns() {
    let config = A2cConfig {
        normalize_reward: true,
        ..A2cConfig::default()
    };
    let mut envs = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
    let mut agent = A2c::new(config, &CartPole::new(), 4, 0).unwrap();
    let (mut envs0, mut plain) = cartpole(4, 0);
    agent.learn(&mut envs, 2_000, 0, &mut []).unwrap();
    plain.learn(&mut envs0, 2_000, 0, &mut []).unwrap();
    assert_ne!(agent.params().values, plain.params().values);
    // CartPole pays 1 a step: the episodes' returns are their lengths, unscaled.
    let n = agent.reward_normalizer().unwrap();
    assert!(n.count() > 1_000.0 && n.var() > 1.0, "{n:?}");
    assert!(agent.recent_mean_return().unwrap() >= 8.0);
}

#[test]
fn cartpole_from_code_reaches_its_threshold_and_the_best_policy_loads_back() {
    let dir = tmp("cartpole");
    let (mut envs, mut agent) = cartpole(8, 0);
    let mut eval = EvalCallback::in_dir(&dir, 20_000, CartPole::new, 10, 1_000_000);
    let mut stop = StopOnReturnThreshold::new(475.0);
    let out = agent
        .learn(&mut envs, 300_000, 0, &mut [&mut eval, &mut stop])
        .unwrap();
    assert!(
        matches!(out.stopped, Some(StopReason::ReturnThreshold { .. })),
        "{out:?}"
    );
    assert!(stop.reached());
    let final_return = eval.final_evaluation().unwrap().mean_return;
    // `best` holds the best evaluation's policy: evaluated again on the same seeds it scores
    // what the callback recorded.
    let best = A2c::load(&dir.join("best.safetensors"), &CartPole::new(), 8).unwrap();
    let again = evaluate_policy(&best.policy(), CartPole::new, 10, 1_000_000).unwrap();
    assert_eq!(Some(again.mean_return), eval.state().best_return);
    assert!(again.mean_return >= final_return);
    assert!(again.mean_return >= 400.0, "{again:?}");
    // `latest` is the learner at the stop.
    let latest = A2c::load(&dir.join("latest.safetensors"), &CartPole::new(), 8).unwrap();
    assert_eq!(latest.params().values, agent.params().values);
    assert_eq!(latest.steps(), agent.steps());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_callbacks_restarting_in_one_round_start_one_segment() {
    let (mut envs, mut agent) = cartpole(4, 0);
    let (mut a, mut b) = (restarter(), restarter());
    learn(
        &mut agent,
        &mut envs,
        LearnOptions::new(400, 0),
        &mut [&mut a, &mut b],
    )
    .unwrap();
    assert_eq!(a.segments, [1, 2]);
    assert_eq!(b.segments, [1, 2]);
}

#[test]
fn a_run_saved_by_eval_callback_in_dir_resumes_bit_for_bit() {
    // Uninterrupted: 1,200 steps with an evaluation (and a segment) every 400.
    let dir = tmp("in-dir-full");
    let (mut envs, mut agent) = cartpole(4, 5);
    let mut eval = EvalCallback::in_dir(&dir, 400, CartPole::new, 3, 1_000_000);
    agent.learn(&mut envs, 1_200, 5, &mut [&mut eval]).unwrap();

    // Stopped at the second evaluation (800 steps), then resumed from its `latest`.
    let part = tmp("in-dir-part");
    let (mut envs2, mut first) = cartpole(4, 5);
    let mut eval2 = EvalCallback::in_dir(&part, 400, CartPole::new, 3, 1_000_000);
    first.learn(&mut envs2, 800, 5, &mut [&mut eval2]).unwrap();
    let latest = part.join("latest.safetensors");
    let point = ResumePoint::of(&Checkpoint::load(&latest).unwrap()).unwrap();
    assert_eq!((point.segment, point.eval.next_eval), (2, 1_200));
    let mut resumed = A2c::load(&latest, &CartPole::new(), 4).unwrap();
    let mut envs3 = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
    let mut eval3 =
        EvalCallback::in_dir(&part, 400, CartPole::new, 3, 1_000_000).resumed(point.eval);
    learn(
        &mut resumed,
        &mut envs3,
        LearnOptions::new(1_200, 5).resume_at(point.segment),
        &mut [&mut eval3],
    )
    .unwrap();
    assert_eq!(resumed.params().values, agent.params().values);
    assert_eq!(eval3.state(), eval.state());
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&part);
}

#[test]
fn evaluating_from_a_step_skips_the_earlier_evaluations_and_trains_alike() {
    // Points every 400 steps to 2,000; the second run evaluates from 1,200 on.
    let counted = |from: u64, dir: &std::path::Path| {
        let (mut envs, mut agent) = cartpole(4, 3);
        let mut at = Vec::new();
        let saves = dir.to_path_buf();
        let mut eval = EvalCallback::new(
            400,
            |a: &A2c| {
                at.push(a.steps());
                Ok(evaluate_policy(&a.policy(), CartPole::new, 3, 1_000_000)?)
            },
            move |a: &A2c, req: epersist_agent::callbacks::SaveRequest<'_>| {
                let point = ResumePoint {
                    segment: req.segment,
                    eval: *req.state,
                };
                Ok(a.save_with_state(
                    &saves.join(format!("{}.safetensors", req.name)),
                    serde_json::to_value(point)?,
                )?)
            },
        )
        .evaluating_from(from);
        agent.learn(&mut envs, 2_000, 3, &mut [&mut eval]).unwrap();
        drop(eval);
        (agent.params().values.clone(), at)
    };
    let all = tmp("from-all");
    let later = tmp("from-later");
    let (every, at_every) = counted(0, &all);
    let (skipping, at_later) = counted(1_200, &later);
    // Training is the same: the skipped points still restart the environments.
    assert_eq!(every, skipping);
    assert_eq!(at_every.len(), 5, "{at_every:?}");
    assert_eq!(at_later, at_every[2..], "{at_later:?} against {at_every:?}");
    // `latest` is saved at every point; `best` comes from an evaluated one.
    let latest = Checkpoint::load(&later.join("latest.safetensors")).unwrap();
    assert_eq!(latest.meta.steps, 2_000);
    let best = Checkpoint::load(&later.join("best.safetensors")).unwrap();
    assert!(best.meta.steps >= 1_200, "{}", best.meta.steps);
    let _ = std::fs::remove_dir_all(&all);
    let _ = std::fs::remove_dir_all(&later);
}

#[test]
fn evaluation_and_export_refuse_what_cannot_be_measured() {
    let agent = A2c::new(A2cConfig::default(), &CartPole::new(), 1, 0).unwrap();
    let e = evaluate_policy(&agent.policy(), CartPole::new, 0, 0).unwrap_err();
    assert!(e.to_string().contains("at least one episode"), "{e}");
    // A policy for 4 observations on an environment of 6 is refused before any step.
    let wide = epersist_env::wrappers::TimeLimit::new(Wide(CartPole::new()), 10).unwrap();
    let e = evaluate_policy(&agent.policy(), || wide.clone(), 2, 0).unwrap_err();
    assert!(
        matches!(
            e,
            epersist_env::EnvError::ObservationShape {
                expected: 4,
                got: 6
            }
        ),
        "{e:?}"
    );
    let e = epersist_agent::export::export_policy(
        &agent.policy(),
        epersist_export::quantize::QFormat::Q15,
        CartPole::new,
        0,
        0,
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("at least one calibration episode"),
        "{e}"
    );
}

/// CartPole seen through 6 observations (the last two always 0): the wrong width for a
/// CartPole policy.
#[derive(Debug, Clone)]
struct Wide(CartPole);

impl epersist_env::Env for Wide {
    fn observation_space(&self) -> &epersist_env::BoxSpace {
        static SPACE: std::sync::OnceLock<epersist_env::BoxSpace> = std::sync::OnceLock::new();
        SPACE.get_or_init(|| epersist_env::BoxSpace::uniform(6, -10.0, 10.0))
    }
    fn action_space(&self) -> &epersist_env::Space {
        self.0.action_space()
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), epersist_env::EnvError> {
        self.0.reset(seed, &mut obs[..4])
    }
    fn step(
        &mut self,
        action: &[f32],
        obs: &mut [f32],
    ) -> Result<epersist_env::Step, epersist_env::EnvError> {
        self.0.step(action, &mut obs[..4])
    }
}

/// gSDE's state (the log-std, the exploration matrices, the generators) survives a checkpoint:
/// a run stopped, saved, loaded and resumed ends where the uninterrupted one does.
#[test]
fn a_gsde_run_resumed_at_a_segment_continues_as_the_uninterrupted_one() {
    for config in [
        A2cConfig {
            use_sde: true,
            n_steps: 8,
            log_std_init: -2.0,
            normalize_obs: true,
            ..A2cConfig::default()
        },
        A2cConfig {
            use_sde: true,
            sde_sample_freq: 3,
            full_std: false,
            use_expln: true,
            learn_features: true,
            n_steps: 8,
            ..A2cConfig::default()
        },
    ] {
        let fresh = || {
            let envs = VecEnv::from_fn(4, |_| Pendulum::new()).unwrap();
            let agent = A2c::new(config.clone(), &Pendulum::new(), 4, 3).unwrap();
            (envs, agent)
        };
        let (mut envs, mut agent) = fresh();
        learn(
            &mut agent,
            &mut envs,
            LearnOptions::new(1_280, 3),
            &mut [&mut restarter()],
        )
        .unwrap();
        let dir = tmp("gsde-resume");
        let path = dir.join("at-640.safetensors");
        let (mut envs2, mut first) = fresh();
        learn(
            &mut first,
            &mut envs2,
            LearnOptions::new(640, 3),
            &mut [&mut restarter()],
        )
        .unwrap();
        first.save(&path).unwrap();
        let ck = Checkpoint::load(&path).unwrap();
        // Pendulum has one action: `full_std` or not, one column.
        assert_eq!(ck.tensors["sde_log_std"].shape, [64, 1]);
        assert_eq!(ck.tensors["sde.exploration"].shape, [4, 64, 1]);
        assert_eq!(ck.meta.learner.as_ref().unwrap().config["use_sde"], true);
        let mut resumed = A2c::load(&path, &Pendulum::new(), 4).unwrap();
        assert_eq!(resumed.sde_exploration(), first.sde_exploration());
        let mut envs3 = VecEnv::from_fn(4, |_| Pendulum::new()).unwrap();
        learn(
            &mut resumed,
            &mut envs3,
            LearnOptions::new(1_280, 3).resume_at(2),
            &mut [&mut restarter()],
        )
        .unwrap();
        assert_eq!(resumed.steps(), agent.steps());
        assert_eq!(resumed.params().values, agent.params().values);
        assert_eq!(resumed.sde_exploration(), agent.sde_exploration());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn gsde_on_discrete_actions_is_refused_by_name() {
    let config = A2cConfig {
        use_sde: true,
        ..A2cConfig::default()
    };
    let err = A2c::new(config, &CartPole::new(), 4, 0).err().unwrap();
    assert!(err.to_string().contains("use_sde"), "{err}");
}
