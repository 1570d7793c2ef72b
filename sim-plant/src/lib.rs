//! Simulated RehabExos plant (filled by the sim-plant work).
