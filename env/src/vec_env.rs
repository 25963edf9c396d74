//! N environments stepped in parallel with rayon, auto-reset, one contiguous observation buffer.

use rayon::prelude::*;

use crate::env::{Env, Step};
use crate::error::EnvError;

/// Statistics of one finished episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeInfo {
    /// Which environment of the batch it ran in.
    pub env_index: usize,
    /// Sum of rewards.
    pub ret: f64,
    /// Number of steps.
    pub len: u32,
    /// Ended by its time limit rather than a terminal state.
    pub truncated: bool,
}

/// Per-environment outputs and episode accumulators, kept together so one rayon task touches
/// one contiguous region.
#[derive(Debug, Clone, Copy, Default)]
struct Slot {
    reward: f32,
    terminated: bool,
    truncated: bool,
    ep_return: f64,
    ep_len: u32,
    /// Steps taken in the current [`VecEnv::par_chunks`] call: orders the episodes that ended.
    call_steps: u32,
}

/// At least this much work per rayon task (ns), so task overhead (~1 µs) stays small.
pub const MIN_TASK_NS: u64 = 50_000;

/// A batch of environments stepped together.
///
/// After [`VecEnv::step`], [`VecEnv::obs`] holds the next observation of every environment; one
/// whose episode ended was reset automatically, its first new observation is in `obs` and its
/// last observation of the old episode in [`VecEnv::final_obs`] (so a learner can bootstrap on
/// truncation). Each environment owns its generator and is seeded `seed + i`, gymnasium's
/// convention, so results are bit-identical whatever the thread count.
pub struct VecEnv<E: Env> {
    envs: Vec<E>,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    slots: Vec<Slot>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    finished: Vec<EpisodeInfo>,
    cost_ns: u64,
    chunk: Option<usize>,
    started: bool,
}

impl<E: Env> VecEnv<E> {
    /// A batch over `envs` (at least one, all with the same spaces).
    pub fn new(envs: Vec<E>) -> Result<Self, VecEnvError> {
        let first = envs.first().ok_or(VecEnvError::Empty)?;
        let obs_dim = first.observation_space().dim();
        let act_dim = first.action_space().flat_dim();
        if let Some(i) = envs.iter().position(|e| {
            e.observation_space().dim() != obs_dim || e.action_space() != first.action_space()
        }) {
            return Err(VecEnvError::MixedSpaces { index: i });
        }
        let cost_ns = u64::from(first.step_cost_hint_ns().max(1));
        let n = envs.len();
        Ok(Self {
            obs_dim,
            act_dim,
            obs: vec![0.0; n * obs_dim],
            final_obs: vec![0.0; n * obs_dim],
            slots: vec![Slot::default(); n],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            finished: Vec::new(),
            cost_ns,
            chunk: None,
            started: false,
            envs,
        })
    }

    /// A batch of `n` environments made by `make(i)`.
    pub fn from_fn(n: usize, make: impl FnMut(usize) -> E) -> Result<Self, VecEnvError> {
        Self::new((0..n).map(make).collect())
    }

    /// Environments per rayon task (default: from [`Env::step_cost_hint_ns`], see
    /// [`VecEnv::chunk`]).
    #[must_use]
    pub fn with_chunk(mut self, chunk: usize) -> Self {
        self.chunk = Some(chunk.max(1));
        self
    }

    /// The environments' step cost hint ([`Env::step_cost_hint_ns`]), in nanoseconds.
    pub fn step_cost_ns(&self) -> u64 {
        self.cost_ns
    }

    /// Environments per rayon task in the current thread pool: the whole batch in one task when
    /// it is cheaper than [`MIN_TASK_NS`], otherwise at least that much work per task (so idle
    /// workers can steal) but never fewer tasks than threads.
    pub fn chunk(&self) -> usize {
        self.chunk_for(self.cost_ns)
    }

    /// [`VecEnv::chunk`] for a task that does `work_ns` per environment (a rollout: its steps
    /// and the policy's work between them) instead of one step.
    pub fn chunk_for(&self, work_ns: u64) -> usize {
        if let Some(c) = self.chunk {
            return c;
        }
        let (n, work_ns) = (self.envs.len(), work_ns.max(1));
        if n as u64 * work_ns < MIN_TASK_NS {
            return n;
        }
        let per_task = (MIN_TASK_NS / work_ns).max(1) as usize;
        per_task
            .min(n.div_ceil(rayon::current_num_threads().max(1)))
            .max(1)
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always false: a batch holds at least one environment.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Values per observation.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Values per action.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The environments, e.g. to read their spaces.
    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// Mutable access to the environments (e.g. to change a setting between episodes).
    pub fn envs_mut(&mut self) -> &mut [E] {
        &mut self.envs
    }

    /// Current observations, `[len × obs_dim]`, row `i` for environment `i`.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Last observation of the episode that ended in the latest step, row `i` valid where
    /// `terminated[i] || truncated[i]`.
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }

    /// Rewards of the latest step.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// Terminal flags of the latest step.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Time-limit flags of the latest step.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Episodes that finished in the latest step.
    pub fn finished(&self) -> &[EpisodeInfo] {
        &self.finished
    }

    /// Resets every environment, environment `i` with seed `seed + i`; returns the observations.
    pub fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        let od = self.obs_dim;
        let chunk = self.chunk();
        self.envs
            .par_chunks_mut(chunk)
            .zip(self.obs.par_chunks_mut(chunk * od))
            .enumerate()
            .try_for_each(|(c, (envs, obs))| {
                for (j, (env, o)) in envs.iter_mut().zip(obs.chunks_mut(od)).enumerate() {
                    let i = (c * chunk + j) as u64;
                    env.reset(Some(seed.wrapping_add(i)), o)?;
                }
                Ok(())
            })?;
        self.slots.fill(Slot::default());
        self.finished.clear();
        self.started = true;
        Ok(&self.obs)
    }

    /// Steps every environment with its row of `actions` (`[len × act_dim]`), resetting those
    /// whose episode ended.
    pub fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        if actions.len() != self.envs.len() * self.act_dim {
            return Err(EnvError::ActionShape {
                expected: self.envs.len() * self.act_dim,
                got: actions.len(),
            });
        }
        let ad = self.act_dim;
        // A state of `()` per environment (a `Vec` of a zero-sized type does not allocate):
        // each chunk finds its environments' action rows from their batch indices.
        let mut unit = vec![(); self.envs.len()];
        self.par_chunks(&mut unit, |chunk, st| {
            for j in 0..st.len() {
                let i = chunk.index(j);
                chunk.step(j, &actions[i * ad..(i + 1) * ad])?;
            }
            Ok(())
        })
    }

    /// Runs `f` on disjoint chunks of the environments in parallel, each chunk with the matching
    /// slice of `state` (one entry per environment). Inside, [`EnvChunk::step`] steps an
    /// environment with the same auto-reset and bookkeeping as [`VecEnv::step`], as many times
    /// as `f` likes: a learner can run a whole rollout per chunk with one fork-join instead of
    /// one per step. Afterwards the per-step accessors describe each environment's last step and
    /// [`VecEnv::finished`] lists every episode that ended, ordered by (step, environment) so the
    /// order does not depend on the thread count.
    pub fn par_chunks<S: Send, F>(&mut self, state: &mut [S], f: F) -> Result<(), EnvError>
    where
        F: Fn(&mut EnvChunk<'_, E>, &mut [S]) -> Result<(), EnvError> + Sync,
    {
        self.par_chunks_with_work(self.cost_ns, state, f)
    }

    /// [`VecEnv::par_chunks`] where `f` does about `work_ns` per environment, which sets how
    /// many environments a task takes ([`VecEnv::chunk_for`]).
    pub fn par_chunks_with_work<S: Send, F>(
        &mut self,
        work_ns: u64,
        state: &mut [S],
        f: F,
    ) -> Result<(), EnvError>
    where
        F: Fn(&mut EnvChunk<'_, E>, &mut [S]) -> Result<(), EnvError> + Sync,
    {
        if !self.started {
            return Err(EnvError::NeedsReset);
        }
        if state.len() != self.envs.len() {
            return Err(EnvError::ActionShape {
                expected: self.envs.len(),
                got: state.len(),
            });
        }
        let (od, chunk) = (self.obs_dim, self.chunk_for(work_ns));
        let run = |c: usize,
                   envs: &mut [E],
                   obs: &mut [f32],
                   final_obs: &mut [f32],
                   slots: &mut [Slot],
                   st: &mut [S]| {
            for slot in slots.iter_mut() {
                slot.call_steps = 0;
            }
            let mut ch = EnvChunk {
                first: c * chunk,
                obs_dim: od,
                envs,
                obs,
                final_obs,
                slots,
                finished: Vec::new(),
            };
            f(&mut ch, st)?;
            Ok(ch.finished)
        };
        let mut all: Vec<(u32, EpisodeInfo)> = if self.envs.len() <= chunk {
            // One chunk: no fork-join (6 % of a single robot step).
            run(
                0,
                &mut self.envs,
                &mut self.obs,
                &mut self.final_obs,
                &mut self.slots,
                state,
            )?
        } else {
            self.envs
                .par_chunks_mut(chunk)
                .zip(self.obs.par_chunks_mut(chunk * od))
                .zip(self.final_obs.par_chunks_mut(chunk * od))
                .zip(self.slots.par_chunks_mut(chunk))
                .zip(state.par_chunks_mut(chunk))
                .enumerate()
                .map(|(c, ((((envs, obs), final_obs), slots), st))| {
                    run(c, envs, obs, final_obs, slots, st)
                })
                .collect::<Result<Vec<Vec<_>>, EnvError>>()?
                .into_iter()
                .flatten()
                .collect()
        };
        all.sort_by_key(|(t, e)| (*t, e.env_index));
        self.finished = all.into_iter().map(|(_, e)| e).collect();
        for (i, slot) in self.slots.iter().enumerate() {
            self.rewards[i] = slot.reward;
            self.terminated[i] = slot.terminated;
            self.truncated[i] = slot.truncated;
        }
        Ok(())
    }
}

/// A chunk of a [`VecEnv`]'s environments, stepped from inside [`VecEnv::par_chunks`].
pub struct EnvChunk<'a, E: Env> {
    first: usize,
    obs_dim: usize,
    envs: &'a mut [E],
    obs: &'a mut [f32],
    final_obs: &'a mut [f32],
    slots: &'a mut [Slot],
    finished: Vec<(u32, EpisodeInfo)>,
}

impl<E: Env> EnvChunk<'_, E> {
    /// Environments in this chunk.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True for an empty chunk.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Index in the whole batch of this chunk's environment `j`.
    pub fn index(&self, j: usize) -> usize {
        self.first + j
    }

    /// Current observation of environment `j`.
    pub fn obs(&self, j: usize) -> &[f32] {
        &self.obs[j * self.obs_dim..(j + 1) * self.obs_dim]
    }

    /// Last observation of the episode that environment `j`'s latest step ended.
    pub fn final_obs(&self, j: usize) -> &[f32] {
        &self.final_obs[j * self.obs_dim..(j + 1) * self.obs_dim]
    }

    /// Steps environment `j`; if the episode ends, keeps its final observation and resets it.
    pub fn step(&mut self, j: usize, action: &[f32]) -> Result<Step, EnvError> {
        let od = self.obs_dim;
        let o = &mut self.obs[j * od..(j + 1) * od];
        let env = &mut self.envs[j];
        let slot = &mut self.slots[j];
        let s = env.step(action, o)?;
        slot.reward = s.reward;
        slot.terminated = s.terminated;
        slot.truncated = s.truncated;
        slot.ep_return += f64::from(s.reward);
        slot.ep_len += 1;
        if s.done() {
            self.final_obs[j * od..(j + 1) * od].copy_from_slice(o);
            self.finished.push((
                slot.call_steps,
                EpisodeInfo {
                    env_index: self.first + j,
                    ret: slot.ep_return,
                    len: slot.ep_len,
                    truncated: s.truncated && !s.terminated,
                },
            ));
            slot.ep_return = 0.0;
            slot.ep_len = 0;
            env.reset(None, o)?;
        }
        slot.call_steps += 1;
        Ok(s)
    }
}

/// Why a [`VecEnv`] could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VecEnvError {
    /// No environments were given.
    #[error("a VecEnv needs at least one environment")]
    Empty,
    /// An environment's spaces differ from the first one's.
    #[error("environment {index} has different observation or action spaces from environment 0")]
    MixedSpaces {
        /// The first mismatching environment.
        index: usize,
    },
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cartpole::tests::balancing_action;
    use crate::cartpole::{CartPole, MAX_EPISODE_STEPS};
    use crate::rng::rng_from_seed;
    use rand::RngExt;

    /// Eight CartPoles are one task for a step (240 ns of work), but a rollout that does 11 µs
    /// per environment splits them between two threads; a fixed chunk overrides both.
    #[test]
    fn tasks_are_sized_by_the_work_they_do() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
        pool.install(|| {
            assert_eq!(envs.chunk(), 8);
            assert_eq!(envs.chunk_for(envs.step_cost_ns()), 8);
            assert_eq!(envs.chunk_for(11_000), 4);
            assert_eq!(envs.chunk_for(30_000), 1);
        });
        let fixed = VecEnv::from_fn(8, |_| CartPole::new())
            .unwrap()
            .with_chunk(3);
        assert_eq!(fixed.chunk_for(11_000), 3);
    }

    /// Runs `steps` random-action steps on `n` CartPoles in a pool of `threads` threads and
    /// returns every observation, reward and flag seen.
    fn trace(
        threads: usize,
        n: usize,
        steps: usize,
        chunk: usize,
    ) -> Vec<(Vec<f32>, Vec<f32>, Vec<bool>)> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut v = VecEnv::from_fn(n, |_| CartPole::new())
                .unwrap()
                .with_chunk(chunk);
            v.reset(42).unwrap();
            let mut rng = rng_from_seed(9);
            let mut out = Vec::new();
            for _ in 0..steps {
                let acts: Vec<f32> = (0..n).map(|_| rng.random_range(0..2u8) as f32).collect();
                v.step(&acts).unwrap();
                out.push((
                    v.obs().to_vec(),
                    v.rewards().to_vec(),
                    v.terminated().to_vec(),
                ));
            }
            out
        })
    }

    #[test]
    fn identical_trajectories_for_one_and_two_threads() {
        let one = trace(1, 16, 300, 3);
        let two = trace(2, 16, 300, 3);
        assert_eq!(one, two);
    }

    /// A rollout's section (every environment 200 steps inside one `par_chunks`, in chunks of
    /// three on two threads) ends the same episodes, listed in the same order, as 200 calls of
    /// `step` would: ordered by step, then by environment.
    #[test]
    fn a_section_lists_the_episodes_that_ended_as_stepping_one_by_one_would() {
        let (n, steps) = (10, 200);
        let mut rng = rng_from_seed(5);
        let actions: Vec<f32> = (0..n * steps)
            .map(|_| rng.random_range(0..2u8) as f32)
            .collect();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            let make = || {
                let mut v = VecEnv::from_fn(n, |_| CartPole::new())
                    .unwrap()
                    .with_chunk(3);
                v.reset(7).unwrap();
                v
            };
            let mut one_by_one = make();
            let mut expected = Vec::new();
            for t in 0..steps {
                one_by_one.step(&actions[t * n..(t + 1) * n]).unwrap();
                expected.extend_from_slice(one_by_one.finished());
            }
            let mut section = make();
            let mut idx: Vec<usize> = (0..n).collect();
            section
                .par_chunks(&mut idx, |chunk, idx| {
                    for (j, &e) in idx.iter().enumerate() {
                        for t in 0..steps {
                            chunk.step(j, &actions[t * n + e..t * n + e + 1])?;
                        }
                    }
                    Ok(())
                })
                .unwrap();
            assert!(expected.len() > 2 * n, "random pushes end many episodes");
            assert_eq!(section.finished(), &expected[..]);
            assert_eq!(section.obs(), one_by_one.obs());
        });
    }

    #[test]
    fn auto_reset_keeps_the_final_observation_and_flags() {
        let mut v = VecEnv::from_fn(3, |_| CartPole::new()).unwrap();
        v.reset(1).unwrap();
        let mut ended = 0;
        let mut steps_in_episode = [0u32; 3];
        for _ in 0..200 {
            // Always pushing right topples every pole within a few dozen steps.
            v.step(&[1.0; 3]).unwrap();
            for (i, steps) in steps_in_episode.iter_mut().enumerate() {
                *steps += 1;
                if v.terminated()[i] {
                    ended += 1;
                    let fin = &v.final_obs()[i * 4..i * 4 + 4];
                    let theta = fin[2].abs();
                    let x = fin[0].abs();
                    assert!(
                        theta > 0.2094 || x > 2.4,
                        "terminated inside the bounds: {fin:?}"
                    );
                    let new = &v.obs()[i * 4..i * 4 + 4];
                    assert!(new.iter().all(|s| s.abs() <= 0.05), "not reset: {new:?}");
                    let info = v.finished().iter().find(|e| e.env_index == i).unwrap();
                    assert_eq!(info.len, *steps);
                    assert_eq!(info.ret, f64::from(*steps));
                    assert!(!info.truncated);
                    *steps = 0;
                }
                assert!(!v.truncated()[i]);
            }
        }
        assert!(ended >= 3);
    }

    #[test]
    fn truncation_is_flagged_and_not_terminal() {
        let mut v = VecEnv::from_fn(1, |_| CartPole::new()).unwrap();
        v.reset(0).unwrap();
        let mut obs = [0.0; 4];
        v.envs_mut()[0].set_state([0.0; 4], &mut obs).unwrap();
        for k in 0..MAX_EPISODE_STEPS {
            let a = balancing_action(&v.obs()[..4]);
            v.step(&[a]).unwrap();
            assert!(!v.terminated()[0], "fell at step {k}");
        }
        assert!(v.truncated()[0]);
        assert_eq!(v.finished()[0].len, MAX_EPISODE_STEPS);
        assert!(v.finished()[0].truncated);
    }

    #[test]
    fn refuses_bad_input() {
        let mut v = VecEnv::from_fn(2, |_| CartPole::new()).unwrap();
        assert_eq!(v.step(&[0.0, 0.0]), Err(EnvError::NeedsReset));
        v.reset(0).unwrap();
        assert!(matches!(v.step(&[0.0]), Err(EnvError::ActionShape { .. })));
        assert!(VecEnv::<CartPole>::new(vec![]).is_err());
    }
}
