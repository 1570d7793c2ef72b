//! How a run is paced: by the clock, or in lockstep with the plant's ticks. One type for
//! every process, node and driver; what it decides differs per role (how staleness is
//! judged, what a missing command means, whether control traffic may be dropped).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Real time (paced by the monotonic clock, never waiting for the network) or lockstep
/// (every tick waits for every joint's answer: deterministic, as fast as possible).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Pacing {
    #[serde(rename = "realtime")]
    RealTime,
    #[serde(rename = "lockstep")]
    Lockstep,
}

impl Pacing {
    /// The name on the command line (`--timing`) and in every status document.
    pub const fn as_str(self) -> &'static str {
        match self {
            Pacing::RealTime => "realtime",
            Pacing::Lockstep => "lockstep",
        }
    }
}

impl fmt::Display for Pacing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A `--timing` value that is neither `realtime` nor `lockstep`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("timing {0:?}: expected realtime or lockstep")]
pub struct PacingError(pub String);

impl FromStr for Pacing {
    type Err = PacingError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "realtime" => Ok(Pacing::RealTime),
            "lockstep" => Ok(Pacing::Lockstep),
            other => Err(PacingError(other.to_owned())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_names_round_trip_and_a_bad_one_is_named() {
        for pacing in [Pacing::RealTime, Pacing::Lockstep] {
            assert_eq!(pacing.as_str().parse::<Pacing>(), Ok(pacing));
            let json = serde_json::to_string(&pacing).unwrap_or_default();
            assert_eq!(json, format!("\"{pacing}\""));
        }
        let err = "real-time".parse::<Pacing>().err().map(|e| e.to_string());
        assert_eq!(
            err.as_deref(),
            Some("timing \"real-time\": expected realtime or lockstep")
        );
    }
}
