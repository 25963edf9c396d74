//! The policy → fixed-point exporter: quantises a policy (q7/q15 power-of-two formats for the
//! `epersist-qmlp` kernel), measures it against the f32 policy, and writes Rust source that a
//! microcontroller crate includes. [`check`] is the gate an export must pass; `epersist_agent::export::export_policy` exports
//! any environment's policy from code (the source depends on `epersist-qmlp` alone); a robot checkpoint's export also
//! carries its loop contract (`LOOP`) for the robot's firmware ([`quantize::firmware_source`]).
//! [`embed`] is what the firmware policy crate's build script runs.

pub mod check;
pub mod embed;
pub mod quantize;
