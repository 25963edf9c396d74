//! No code: this crate exists for its manifest, which asks for the features both README builds
//! must agree on (see `Cargo.toml`).
