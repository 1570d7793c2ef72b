//! The project's experiments: in-process scenarios that step the real regulator against
//! the real plant with no network (the `exo-lab` binary), and, under `tests/`, the
//! multi-process integration tests that start the real binaries.
//!
//! - [`inprocess`]: one scenario run, lockstep by construction, with its trace and metrics.

pub mod inprocess;
