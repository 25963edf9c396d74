//! Classical control beside the learned one: the controllers `eval` compares on the same
//! episodes (the shipped PID cascade, the paper's PID gains, LQR and trained policies, all run
//! through the firmware's own loop), the LQR design, and the paper's linear analysis of the
//! cart-pole and the closed loop that `epersist analyze` prints.

pub mod analysis;
pub mod controllers;
pub mod lqr;
