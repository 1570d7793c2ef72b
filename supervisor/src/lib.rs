//! Supervisor: gravity, exercises and the safety envelope (issue 5; not built yet).
