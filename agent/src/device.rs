//! The one place the compute device is chosen, so switching backend is one line.

use burn::tensor::Device;

/// The plain (no-autodiff) CPU device of the compiled backend: ndarray by default (the user's
/// choice), flex with `--no-default-features --features flex`.
#[allow(deprecated)] // burn 0.22 deprecates ndarray in favour of flex; the user asked for ndarray
pub fn cpu() -> Device {
    #[cfg(feature = "ndarray")]
    {
        Device::ndarray()
    }
    #[cfg(all(feature = "flex", not(feature = "ndarray")))]
    {
        Device::flex()
    }
}

/// The autodiff device wrapping [`cpu`], for the update.
pub fn autodiff() -> Device {
    cpu().autodiff()
}

/// Name of the compiled backend, for logs and benchmarks.
pub const BACKEND: &str = if cfg!(feature = "ndarray") {
    "ndarray"
} else {
    "flex"
};
