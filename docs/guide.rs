//! The guide's chapters (`docs/src/`) as doctests of the root package, so that every Rust example
//! in them is compiled and run by `cargo test --workspace --release`, and a chapter whose example
//! breaks fails the tests. Nothing here is built outside doctests.

#[cfg(doctest)]
#[doc = include_str!("src/getting-started.md")]
pub struct GettingStarted;

#[cfg(doctest)]
#[doc = include_str!("src/training.md")]
pub struct Training;

#[cfg(doctest)]
#[doc = include_str!("src/control.md")]
pub struct Control;

#[cfg(doctest)]
#[doc = include_str!("src/export.md")]
pub struct Export;

#[cfg(doctest)]
#[doc = include_str!("src/board.md")]
pub struct Board;

#[cfg(doctest)]
#[doc = include_str!("src/web-remote.md")]
pub struct WebRemote;

#[cfg(doctest)]
#[doc = include_str!("src/sysid.md")]
pub struct Sysid;

#[cfg(doctest)]
#[doc = include_str!("src/reference/protocol.md")]
pub struct Protocol;

#[cfg(doctest)]
#[doc = include_str!("src/reference/checkpoint.md")]
pub struct CheckpointFormat;

#[cfg(doctest)]
#[doc = include_str!("src/reference/loop-contract.md")]
pub struct LoopContract;

#[cfg(doctest)]
#[doc = include_str!("src/reference/robot-model.md")]
pub struct RobotModel;

#[cfg(doctest)]
#[doc = include_str!("src/reference/architecture.md")]
pub struct Architecture;

#[cfg(doctest)]
#[doc = include_str!("src/reference/guarantees.md")]
pub struct Guarantees;

#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct Readme;
