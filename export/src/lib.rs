//! The checkpoint → fixed-point exporter: quantises a robot checkpoint's policy (q7/q15
//! power-of-two formats for the firmware's `qmlp` kernel), measures its error against the f32
//! policy, and writes the Rust source the firmware build embeds — weights and the loop contract
//! (`LOOP`) as data. [`embed`] is what the firmware policy crate's build script runs.

pub mod embed;
pub mod quantize;
