//! The typed JSON documents the processes publish and answer, which tools and tests
//! parse as structs: each role's status (published about 10 times a second), its info
//! (the answer on its `info` queryable) and its replies to operator requests. Field
//! names are part of the interface (docs/monitoring.md lists them).

pub mod agent;
pub mod plant;
pub mod supervisor;
