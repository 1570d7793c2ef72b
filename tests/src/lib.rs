//! The project's experiments: scenarios that run the real nodes on the in-memory driver
//! with no network (the `exo-lab` binary), and, under `tests/`, the multi-process
//! integration tests that start the real binaries.
//!
//! - [`ident`]: identification of the joint's resonance from a chirp (simulated or recorded).
//! - [`in_memory`]: the in-memory driver: several nodes on one simulated clock, with
//!   latency, loss and stalls per link, in order, and link faults scripted over a window
//!   of time; deterministic.
//! - [`faults`]: fault injection for the multi-process tests (seeded kill points, a
//!   probe that times detections, floods, the motor-limit check over a trace).
//! - [`bench`]: the pure parts of `exo-lab bench-loop` (`/proc` parsing, the report).
//! - [`deploy`]: `exo-lab deploy`: a deployment file's files checked, its certificates
//!   made, its systemd units and command lines.
//! - [`freeze`]: a monitor of the machine's own stalls (a host's steal), so a real-time
//!   test can tell a deadline the machine missed from one the system missed.
//! - [`floor`]: the pure parts of the topology floor of `exo-lab bench-loop` (the loop's
//!   shape in raw UDP: datagrams, the tally of replies with late and missed, documents).
//! - [`launch`]: tracking statistics and the live view of `exo-lab launch`.
//! - [`nodes`]: the real nodes wired in memory: the rig, the supervised arm (lockstep or
//!   real time, with per-joint link delays and losses scripted tick by tick).
//! - [`netns`]: network namespaces as compute nodes (root only).
//! - [`procs`]: the real binaries, started on free loopback ports for multi-process tests.
//! - [`soak`]: `exo-lab soak`: the multi-process tests' filter, nextest's result lines,
//!   pass rates.
//! - [`relay`]: a fault-injecting TCP relay (delay, jitter, loss as stalls, partition).
//! - [`reproduce`]: the paper reproduced, tuned and stretched: `exo-lab reproduce`.
//! - [`study`]: one scenario run on the real plant and agent nodes in lockstep, with what
//!   a study varies (mismatch, delay, weights, exact states), its trace and metrics.
//! - [`system`]: the whole supervised system (plant, agents, supervisor) as processes.

pub mod bench;
pub mod deploy;
pub mod faults;
pub mod floor;
pub mod freeze;
pub mod ident;
pub mod in_memory;
pub mod launch;
pub mod netns;
pub mod nodes;
pub mod procs;
pub mod relay;
pub mod reproduce;
pub mod soak;
pub mod study;
pub mod system;
