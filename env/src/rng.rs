//! The environments' random number generator: seeded, portable, and the same on every platform.

use rand::SeedableRng;

/// Every environment owns one of these, so results never depend on thread scheduling.
/// PCG-64 (MCG variant) is fast, small, and its output is fixed by its specification, unlike
/// `StdRng`, whose algorithm may change between rand versions.
pub type EnvRng = rand_pcg::Pcg64Mcg;

/// A generator from a 64-bit seed.
pub fn rng_from_seed(seed: u64) -> EnvRng {
    EnvRng::seed_from_u64(seed)
}
