//! `joint-agent blackbox replay FILE`: plays a joint-agent's black-box recording back through the
//! agent's own core (`joint_agent::blackbox::replay`: the same `AgentCore` and regulator
//! code, restored from the window's first checkpoint, fed the recorded sensor samples,
//! setpoints, commands and ticks at their recorded agent clock) and checks record ==
//! replay bit for bit. Deterministic and offline: no Zenoh, no clock, no plant physics
//! (the recording holds what the plant sent; re-simulating the plant would need its
//! state and noise streams, which the agent never sees).

use std::path::Path;

use anyhow::{Context, Result, bail};
use joint_agent::blackbox::{format, replay};

/// Replays `path`; prints the report (JSON); fails on a divergence.
pub fn run(path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let file = format::decode(&bytes).with_context(|| format!("decoding {}", path.display()))?;
    let report = replay::replay(&file).with_context(|| format!("replaying {}", path.display()))?;
    println!("{}", serde_json::to_string(&report)?);
    if let Some(d) = &report.divergence {
        bail!(
            "record != replay: first divergence at record {} ({}), field {}: recorded {}, replayed {}",
            d.index,
            d.kind,
            d.field,
            d.recorded,
            d.replayed
        );
    }
    let ticks = report
        .ticks
        .map_or_else(|| "none".to_owned(), |(a, b)| format!("{a}..={b}"));
    eprintln!(
        "joint-agent blackbox replay: record == replay, bit for bit: {} records ({} sensor samples, plant ticks {ticks}) replayed from the checkpoint before record {}; {} records in the file",
        report.records_replayed,
        report.sensor_samples_replayed,
        report.started_at_index,
        report.records_in_file
    );
    Ok(())
}
