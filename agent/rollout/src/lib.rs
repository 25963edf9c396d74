//! Running a policy on any environment, free of Burn: the one episode loop every evaluation,
//! calibration and the trainer's episodes go through ([`evaluation::run_episode`]),
//! [`evaluation::evaluate_policy`], and export from code with calibration rollouts
//! ([`export::export_policy`]). What reads a policy without training one (the web server's export
//! gate) depends on this crate, not on the learner; `epersist-agent` re-exports both modules.

pub mod evaluation;
pub mod export;
