//! Where rehabexos-control meets Zenoh and the operating system. The nodes and the
//! maths know neither; the binaries take their shared flags from here.
//!
//! - [`session`]: the shared Zenoh command-line flags ([`ZenohArgs`]) and the session
//!   configuration built from them per [`Role`].
//! - [`context`]: [`ZenohContext`], the one way a zenoh error says what it was doing.
//! - [`qos`]: the priority, congestion control and express choice per kind of traffic.
//! - [`runner`]: the Zenoh driver, which runs any `protocol::node::Node` in a process;
//!   [`spin`]: how it waits for a real-time deadline.
//! - [`realtime`]: the `--rt-priority` flag (SCHED_FIFO for every thread of a process),
//!   the one module with `unsafe` code.

pub mod context;
pub mod deployment;
pub mod flags;
pub mod qos;
pub mod realtime;
pub mod runner;
pub mod session;
pub mod spin;

pub use context::{ZenohContext, ZenohError};
pub use qos::{PublisherQos, Traffic, publisher_qos};
pub use session::{
    DEFAULT_HUB_ENDPOINT, LinkSecurity, Role, SessionError, ZenohArgs, ZenohMode,
    free_loopback_port, is_local_endpoint,
};

/// Zenoh's own log on stderr when `RUST_LOG` asks for it (e.g.
/// `RUST_LOG=zenoh_transport=debug` shows links opening and closing); silent otherwise.
/// On stderr, since stdout carries the processes' JSON summaries. Every binary calls it
/// first.
pub fn init_zenoh_log() {
    if let Ok(filter) = tracing_subscriber::EnvFilter::try_from_default_env() {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_thread_names(true)
            .try_init();
    }
}
