//! `exo-lab reproduce`: the paper's figures re-run, and where the design stops.
pub mod identification;
pub mod plot;
