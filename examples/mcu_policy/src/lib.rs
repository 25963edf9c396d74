//! A CartPole policy on a microcontroller: `epersist export` wrote `policy.q15.rs` from
//! `cartpole.safetensors`; this crate includes it and acts with the fixed-point kernel, with no
//! heap and no floats inside the network.
//!
//! ```text
//! epersist export examples/mcu_policy/cartpole.safetensors --out examples/mcu_policy/src/policy.q15.rs
//! cd examples/mcu_policy && cargo build --release --target thumbv7em-none-eabihf
//! ```
#![no_std]

/// The exported policy: `POLICY`, `OBS_DIM`, the buffer sizes.
pub mod policy {
    include!("policy.q15.rs");
}

pub use epersist_qmlp::QError;

/// Push left (0) or right (1) for a CartPole observation `[x, ẋ, θ, θ̇]`.
pub fn act(obs: &[f32; policy::OBS_DIM]) -> Result<u8, QError> {
    let mut input = [0i16; policy::INPUT_LEN];
    let mut scratch = [0i16; policy::SCRATCH_LEN];
    let a = policy::POLICY.act(obs, &mut input, &mut scratch)?;
    Ok(a as u8)
}

/// The same for a C caller (`obs` points at [`policy::OBS_DIM`] floats): the action, or −1 if
/// the network cannot run.
///
/// # Safety
/// `obs` must point at `OBS_DIM` readable, initialised `f32`s.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cartpole_act(obs: *const f32) -> i32 {
    // SAFETY: the caller's contract above.
    let obs = unsafe { &*obs.cast::<[f32; policy::OBS_DIM]>() };
    act(obs).map_or(-1, i32::from)
}
