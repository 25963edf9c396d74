//! The training recipe of the built-in environments, as `epersist train` runs it: the learner
//! loop (`epersist_agent::learn`) with evaluation by the robot's control score (the mean return
//! for CartPole), `best`/`latest` checkpoints, TensorBoard, resume bit for bit, the run lock
//! that keeps two runs out of one directory, and the run's summary.

pub mod chosen_learner;
pub mod run_lock;
pub mod training;
