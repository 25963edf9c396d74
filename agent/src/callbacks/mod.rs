//! Callbacks of the learner loop ([`crate::learn::learn`]): the trait, and the built-ins a run
//! usually wants (Stable-Baselines3's `EvalCallback`, `StopTrainingOnRewardThreshold`, its
//! TensorBoard output and progress bar, and a stop on Ctrl-C).

mod callback;
mod eval;
mod interrupt;
mod progress;
mod tensorboard;
mod threshold;

pub use callback::{Callback, CallbackError, Flow, LoopContext, StopReason};
pub use eval::{EvalCallback, EvalState, ResumePoint, SaveRequest, Scored, null_as_neg_inf};
pub use interrupt::{SIGINT, SIGTERM, StopOnInterrupt};
pub use progress::ProgressBar;
pub use tensorboard::{TensorBoard, truncate_after};
pub use threshold::StopOnReturnThreshold;
