//! The typed JSON documents the processes publish and answer, which tools and tests
//! parse as structs: each role's status (published about 10 times a second), its info
//! (the answer on its `info` queryable) and its replies to operator requests. Field
//! names are part of the interface (docs/monitoring.md lists them).

pub mod agent;
pub mod plant;
pub mod supervisor;

use serde::{Deserialize, Serialize};

/// How a process's Zenoh links are protected: every status document says it (`links`),
/// so a monitor sees a process that was started without protection off loopback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinkSecurity {
    /// Without TLS and the access control, but every endpoint on loopback (or a unix
    /// socket) and no multicast scouting: nothing off this machine can reach the process.
    Loopback,
    /// Every endpoint TLS with mutual authentication, and the deny-by-default access
    /// control on (on loopback or off it).
    Secured,
    /// Endpoints off loopback without that, started with `--insecure`: anyone who can
    /// reach them can put setpoints, motor commands or e-stops.
    Insecure,
}

impl LinkSecurity {
    pub const fn as_str(self) -> &'static str {
        match self {
            LinkSecurity::Loopback => "loopback",
            LinkSecurity::Secured => "secured",
            LinkSecurity::Insecure => "insecure",
        }
    }
}
