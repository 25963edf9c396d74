//! Gymnasium's wrappers on a user's own environment: actions reach it clipped and rescaled as
//! Gymnasium maps them, episodes are cut by the time limit, statistics are kept, and the
//! stack runs in a `VecEnv`.

use epersist_env::wrappers::{ClipAction, RecordEpisodeStatistics, RescaleAction, TimeLimit};
use epersist_env::{BoxSpace, Env, EnvError, Space, Step, VecEnv, check_obs, check_shapes};

/// A user's environment: a torque in [−2, 2] per joint (two joints), the reward the first
/// torque it got, never-ending unless told.
#[derive(Debug, Clone)]
struct Torques {
    obs: BoxSpace,
    action: Space,
    last: Vec<f32>,
    end_after: Option<u32>,
    t: u32,
}

impl Torques {
    fn new() -> Self {
        Self {
            obs: BoxSpace::uniform(1, -1.0, 1.0),
            action: Space::Box(BoxSpace::new(vec![-2.0, 0.0], vec![2.0, 4.0]).unwrap()),
            last: vec![],
            end_after: None,
            t: 0,
        }
    }
}

impl Env for Torques {
    fn name(&self) -> &str {
        "torques"
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs
    }
    fn action_space(&self) -> &Space {
        &self.action
    }
    fn reset(&mut self, _seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        check_obs(&self.obs, obs)?;
        self.t = 0;
        obs[0] = 0.0;
        Ok(())
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        check_shapes(&self.action, &self.obs, action, obs)?;
        if action.iter().any(|a| a.is_nan()) {
            return Err(EnvError::custom("a NaN torque"));
        }
        self.last = action.to_vec();
        self.t += 1;
        obs[0] = self.t as f32;
        Ok(Step {
            reward: action[0],
            terminated: self.end_after.is_some_and(|n| self.t >= n),
            truncated: false,
        })
    }
}

#[test]
fn clip_action_clips_each_dimension_to_its_bounds() {
    let mut env = ClipAction::new(Torques::new()).unwrap();
    let mut obs = [0.0];
    env.reset(None, &mut obs).unwrap();
    env.step(&[5.0, -1.0], &mut obs).unwrap();
    assert_eq!(env.inner().last, [2.0, 0.0]);
    env.step(&[-0.5, 3.5], &mut obs).unwrap();
    assert_eq!(env.inner().last, [-0.5, 3.5]);
    // A NaN is passed on for the environment to refuse, not clipped into a valid torque.
    let e = env.step(&[f32::NAN, 1.0], &mut obs).unwrap_err();
    assert_eq!(e.to_string(), "a NaN torque");
    assert!(matches!(
        env.step(&[1.0], &mut obs),
        Err(EnvError::ActionShape {
            expected: 2,
            got: 1
        })
    ));
}

#[test]
fn rescale_action_maps_its_range_linearly_onto_the_environments() {
    let mut env = RescaleAction::new(Torques::new(), -1.0, 1.0).unwrap();
    let Space::Box(b) = env.action_space() else {
        panic!("a Box space")
    };
    assert_eq!((b.low(), b.high()), (&[-1.0, -1.0][..], &[1.0, 1.0][..]));
    let mut obs = [0.0];
    env.reset(None, &mut obs).unwrap();
    // Gymnasium: low + (high − low)·(a − min)/(max − min), clipped to [low, high].
    for (a, want) in [
        ([-1.0, -1.0], [-2.0, 0.0]),
        ([1.0, 1.0], [2.0, 4.0]),
        ([0.0, 0.5], [0.0, 3.0]),
        ([3.0, -7.0], [2.0, 0.0]),
    ] {
        env.step(&a, &mut obs).unwrap();
        assert_eq!(env.inner().last, want, "action {a:?}");
    }
    assert!(RescaleAction::new(Torques::new(), 1.0, 1.0).is_err());
    assert!(RescaleAction::new(Torques::new(), f32::NEG_INFINITY, 1.0).is_err());
}

#[test]
fn time_limit_truncates_and_a_reset_starts_the_count_again() {
    let mut env = TimeLimit::new(Torques::new(), 3).unwrap();
    let mut obs = [0.0];
    for _ in 0..2 {
        env.reset(Some(1), &mut obs).unwrap();
        let steps: Vec<Step> = (0..3)
            .map(|_| env.step(&[0.0, 0.0], &mut obs).unwrap())
            .collect();
        assert!(!steps[0].done() && !steps[1].done());
        assert!(steps[2].truncated && !steps[2].terminated);
        assert_eq!(env.elapsed_steps(), 3);
    }
    // An episode that terminates first is not also truncated.
    let mut inner = Torques::new();
    inner.end_after = Some(2);
    let mut env = TimeLimit::new(inner, 2).unwrap();
    env.reset(None, &mut obs).unwrap();
    env.step(&[0.0, 0.0], &mut obs).unwrap();
    let s = env.step(&[0.0, 0.0], &mut obs).unwrap();
    assert!(s.terminated && s.truncated, "{s:?}");
    assert!(TimeLimit::new(Torques::new(), 0).is_err());
}

#[test]
fn record_episode_statistics_keeps_the_recent_episodes() {
    let mut env =
        RecordEpisodeStatistics::with_buffer_length(TimeLimit::new(Torques::new(), 4).unwrap(), 2);
    let mut obs = [0.0];
    assert_eq!(env.last_episode(), None);
    for k in 1..=3 {
        env.reset(None, &mut obs).unwrap();
        while !env.step(&[k as f32, 0.0], &mut obs).unwrap().done() {}
        let ep = env.last_episode().unwrap();
        assert_eq!((ep.ret, ep.len), (4.0 * k as f64, 4));
    }
    assert_eq!(
        env.return_queue().iter().copied().collect::<Vec<_>>(),
        [8.0, 12.0]
    );
    assert_eq!(
        env.length_queue().iter().copied().collect::<Vec<_>>(),
        [4, 4]
    );
    assert_eq!(env.name(), "torques");
}

#[test]
fn a_stack_of_wrappers_runs_in_a_vec_env() {
    let make = || {
        TimeLimit::new(
            RecordEpisodeStatistics::new(RescaleAction::new(Torques::new(), -1.0, 1.0).unwrap()),
            5,
        )
        .unwrap()
    };
    let mut envs = VecEnv::from_fn(3, |_| make()).unwrap();
    envs.reset(0).unwrap();
    let mut ended = 0;
    for _ in 0..10 {
        envs.step(&[1.0, 1.0, 0.0, 0.0, -1.0, -1.0]).unwrap();
        ended += envs.finished().len();
    }
    // Every environment's episode is cut at 5 steps, twice in 10 steps.
    assert_eq!(ended, 6);
    assert!(
        envs.finished()
            .iter()
            .all(|e| e.len == 5 && [10.0, 0.0, -10.0].contains(&e.ret))
    );
}
