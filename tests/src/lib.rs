//! The project's experiments: in-process scenarios that step the real regulator against
//! the real plant with no network (the `exo-lab` binary), and, under `tests/`, the
//! multi-process integration tests that start the real binaries.
//!
//! - [`ident`]: identification of the joint's resonance from a chirp (simulated or recorded).
//! - [`inprocess`]: one scenario run, lockstep by construction, with its trace and metrics.
//! - [`bench`]: the pure parts of `exo-lab bench-loop` (`/proc` parsing, the report).
//! - [`launch`]: tracking statistics and the live view of `exo-lab launch`.
//! - [`procs`]: the real binaries, started on free loopback ports for multi-process tests.
//! - [`reproduce`]: the paper reproduced, tuned and stretched: `exo-lab reproduce`.
//! - [`system`]: the whole supervised system (plant, agents, supervisor) as processes.

pub mod bench;
pub mod ident;
pub mod inprocess;
pub mod launch;
pub mod procs;
pub mod reproduce;
pub mod system;
