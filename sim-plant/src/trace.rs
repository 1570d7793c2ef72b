//! The per-tick trace of a plant run, as CSV: one row per tick per actuated joint, the
//! state at the tick's sample instant and the motor torque held over the step that
//! follows it. The plant process writes it with `--trace-csv`; the plant's node hands the
//! same rows to an in-memory run ([`rows`]), so the two can be compared line by line.
//!
//! Columns ([`TRACE_CSV_HEADER`]); torques in N m at the output, angles in rad:
//!
//! | column | meaning |
//! |---|---|
//! | `time_s` | `tick * period`: the time the agents' setpoint profiles use (the plant's own clock, accumulated period by period, differs in the last bits) |
//! | `tick` | plant step index of that instant; the sensor sample's `tick` |
//! | `joint` | joint name (`J1`) |
//! | `tau_s_measured_nm` | torque-sensor reading sent to the agent (noise, range) |
//! | `tau_s_true_nm` | `k (theta_l - theta_m)`, what an ideal sensor would read |
//! | `theta_l_rad` | true link angle |
//! | `theta_m_rad` | true motor angle at the output (unquantised) |
//! | `tau_m_cmd_nm` | motor torque held from this tick to the next (the agent's answer, or the previous one on a miss) |
//! | `tau_m_applied_nm` | the same after the drive's saturation |
//! | `tau_l_nm` | interaction torque on the link at the sample instant |
//! | `tau_g_nm` | gravity torque on the link at the sample instant |
//! | `tau_d_nm` | motor-side friction at the sample instant |
//!
//! Numbers are written with Rust's shortest round-trip formatting, so a value read back
//! is bit-for-bit the value written and two identical runs give identical files.

use std::io::{self, Write};

use protocol::JointId;

use crate::plant::PlantSample;

/// The header line, without its newline.
pub const TRACE_CSV_HEADER: &str = "time_s,tick,joint,tau_s_measured_nm,tau_s_true_nm,theta_l_rad,theta_m_rad,tau_m_cmd_nm,tau_m_applied_nm,tau_l_nm,tau_g_nm,tau_d_nm";

/// One row (see the module documentation for the meaning of each field).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    pub time_s: f64,
    pub tick: u64,
    pub joint: JointId,
    pub tau_s_measured_nm: f64,
    pub tau_s_true_nm: f64,
    pub theta_l_rad: f64,
    pub theta_m_rad: f64,
    pub tau_m_cmd_nm: f64,
    pub tau_m_applied_nm: f64,
    pub tau_l_nm: f64,
    pub tau_g_nm: f64,
    pub tau_d_nm: f64,
}

/// The rows of one step: `before` is the sample of the tick (what the agents saw),
/// `after` the sample the step produced, whose truth carries the command the step held
/// and its saturated value. `joints` names the actuated joints and `actuated` gives each
/// one's chain index ([`crate::Plant::actuated_joints`]); both in command order.
pub fn rows<'a>(
    period_s: f64,
    joints: &'a [JointId],
    actuated: &'a [usize],
    before: &'a PlantSample,
    after: &'a PlantSample,
) -> impl Iterator<Item = TraceRow> + 'a {
    joints.iter().zip(actuated).zip(&before.sensors).filter_map(
        move |((&joint, &chain), sensor)| {
            let now = before.truth.get(chain)?;
            let held = after.truth.get(chain)?;
            Some(TraceRow {
                time_s: before.step_index as f64 * period_s,
                tick: before.step_index,
                joint,
                tau_s_measured_nm: sensor.tau_s_nm,
                tau_s_true_nm: now.tau_s_nm,
                theta_l_rad: now.theta_l_rad,
                theta_m_rad: now.theta_m_rad,
                tau_m_cmd_nm: held.tau_m_cmd_nm,
                tau_m_applied_nm: held.tau_m_nm,
                tau_l_nm: now.tau_l_nm,
                tau_g_nm: now.tau_g_nm,
                tau_d_nm: now.tau_d_nm,
            })
        },
    )
}

/// Writes the header, then rows, to any writer (the binary gives it a buffered file).
#[derive(Debug)]
pub struct TraceWriter<W: Write> {
    out: W,
    rows: u64,
}

impl<W: Write> TraceWriter<W> {
    /// Writes the header line.
    pub fn new(mut out: W) -> io::Result<Self> {
        writeln!(out, "{TRACE_CSV_HEADER}")?;
        Ok(Self { out, rows: 0 })
    }

    pub fn write_row(&mut self, row: &TraceRow) -> io::Result<()> {
        let TraceRow {
            time_s,
            tick,
            joint,
            tau_s_measured_nm,
            tau_s_true_nm,
            theta_l_rad,
            theta_m_rad,
            tau_m_cmd_nm,
            tau_m_applied_nm,
            tau_l_nm,
            tau_g_nm,
            tau_d_nm,
        } = row;
        writeln!(
            self.out,
            "{time_s},{tick},{joint},{tau_s_measured_nm},{tau_s_true_nm},{theta_l_rad},{theta_m_rad},{tau_m_cmd_nm},{tau_m_applied_nm},{tau_l_nm},{tau_g_nm},{tau_d_nm}"
        )?;
        self.rows += 1;
        Ok(())
    }

    /// Rows written (the header not counted).
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Flushes and hands back the writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{Scenario, ScenarioOptions};

    #[test]
    fn header_names_every_field_in_order() {
        let columns: Vec<&str> = TRACE_CSV_HEADER.split(',').collect();
        assert_eq!(
            columns,
            [
                "time_s",
                "tick",
                "joint",
                "tau_s_measured_nm",
                "tau_s_true_nm",
                "theta_l_rad",
                "theta_m_rad",
                "tau_m_cmd_nm",
                "tau_m_applied_nm",
                "tau_l_nm",
                "tau_g_nm",
                "tau_d_nm",
            ]
        );
    }

    #[test]
    fn rows_round_trip_and_carry_the_held_command() {
        let config = protocol::SystemConfig::embedded().unwrap();
        let mut s = Scenario::build("fig8", &config, &ScenarioOptions::default()).unwrap();
        let joints: Vec<JointId> = s.joints.iter().map(|j| j.parse().unwrap()).collect();
        let actuated = s.plant.actuated_joints().to_vec();
        let mut writer = TraceWriter::new(Vec::new()).unwrap();
        let mut written = Vec::new();
        // A command beyond the drive's limit, so applied differs from commanded.
        for command_nm in [1.5, -2.25, 1e6] {
            let before = s.plant.sample().clone();
            let after = s.plant.step(&[command_nm], 1e-3).unwrap().clone();
            for row in rows(1e-3, &joints, &actuated, &before, &after) {
                assert_eq!(row.tick, before.step_index);
                assert_eq!(row.tau_m_cmd_nm, command_nm);
                writer.write_row(&row).unwrap();
                written.push(row);
            }
        }
        assert_eq!(writer.rows(), 3);
        // The limit from the configuration the scenario names, not from the plant, so a
        // plant that lost or altered the limit on the way in fails here too.
        let limit_nm = config
            .actuator(&s.actuators[0])
            .unwrap()
            .motor_torque_max_nm;
        assert!(
            limit_nm > 2.25,
            "the first two commands must lie inside the limit"
        );
        assert_eq!(written[0].tau_m_applied_nm, 1.5);
        assert_eq!(written[1].tau_m_applied_nm, -2.25);
        assert_eq!(written[2].tau_m_applied_nm, limit_nm);
        let text = String::from_utf8(writer.finish().unwrap()).unwrap();
        // The header and one line per row, so the zip below checks every row.
        assert_eq!(text.lines().count(), 1 + written.len());
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TRACE_CSV_HEADER));
        for (line, row) in lines.zip(&written) {
            let f: Vec<&str> = line.split(',').collect();
            assert_eq!(f.len(), 12);
            assert_eq!(f[1].parse::<u64>().unwrap(), row.tick);
            assert_eq!(f[2], "J1");
            // Shortest round-trip formatting: bit-for-bit equal when read back.
            assert_eq!(
                f[3].parse::<f64>().unwrap().to_bits(),
                row.tau_s_measured_nm.to_bits()
            );
            assert_eq!(
                f[5].parse::<f64>().unwrap().to_bits(),
                row.theta_l_rad.to_bits()
            );
            assert_eq!(
                f[7].parse::<f64>().unwrap().to_bits(),
                row.tau_m_cmd_nm.to_bits()
            );
            assert_eq!(
                f[8].parse::<f64>().unwrap().to_bits(),
                row.tau_m_applied_nm.to_bits()
            );
            assert_eq!(
                f[11].parse::<f64>().unwrap().to_bits(),
                row.tau_d_nm.to_bits()
            );
        }
    }
}
