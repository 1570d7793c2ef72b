//! The lost-samples study of the reproduction report: the supervised arm holding still
//! (`arm-hold`, real time on the simulated clock, one period of loop delay on every
//! joint) while every joint sees only every `k`-th sensor sample, with the paper's one
//! design alone and with the shipped agents, which fall back to a slower law while their
//! samples come late (docs/control.md, "The fallback law").

use anyhow::Context;
use protocol::SystemConfig;
use serde::{Deserialize, Serialize};

use crate::nodes::{Arm, ArmOptions, ArmRecord, JointLinkFault};

/// The loss starts here and lasts to the end of the run.
pub const LOSS_FROM_TICK: u64 = 1000;
pub const LOSS_TO_TICK: u64 = 5000;
/// Figures from a second into the loss.
pub const SETTLED_TICK: u64 = LOSS_FROM_TICK + 1000;

/// One joint of a lossy run, from [`SETTLED_TICK`] on (to where the run stopped, if a
/// latched fault stopped it).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct LossyJoint {
    /// The largest peak-to-peak `tau_s` over the 1 s windows.
    pub worst_1s_p2p_nm: f64,
    /// The true `tau_l`'s mean (the static transparency error) and rms.
    pub mean_tau_l_nm: f64,
    pub rms_tau_l_nm: f64,
    pub torque_limited_steps: u64,
    /// The first tick the true `|tau_s|` reached the sensor's range, if it did.
    pub out_of_range_tick: Option<u64>,
}

/// Every joint seeing every `every`-th sample (1: none lost), both ways.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LossyCase {
    pub every: u64,
    pub design_alone: Vec<LossyJoint>,
    pub with_fallback: Vec<LossyJoint>,
}

/// The cases, and J4's true `tau_s` at every 4th sample (time s, design alone, with the
/// fallback) for the plot.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LostSamplesStudy {
    pub cases: Vec<LossyCase>,
    #[serde(skip)]
    pub j4_every_4th: Vec<(f64, f64, f64)>,
}

/// `config`'s arm in arm-hold with `options`, planned to `until`: every joint with
/// `delay_periods` of loop delay, the joints in `joints` seeing every `every`-th sample
/// from [`LOSS_FROM_TICK`] to `until` (1: none lost). Not run yet.
pub fn lossy_set_up(
    config: &SystemConfig,
    options: &ArmOptions,
    joints: &[usize],
    every: u64,
    delay_periods: u64,
    until: u64,
) -> anyhow::Result<Arm> {
    let mut arm = Arm::with_options(config, "arm-hold", 1, until as f64 / 1000.0, options)?;
    for joint in 0..arm.agents.len() {
        arm.delay_commands(joint, delay_periods)?;
    }
    for &joint in joints.iter().filter(|_| every > 1) {
        arm.fault_link(&JointLinkFault {
            joint,
            from_tick: LOSS_FROM_TICK,
            until_tick: until,
            sample_delay_ticks: 0,
            sample_jitter_ns: 0,
            command_delay_ticks: 0,
            command_jitter_ns: 0,
            sample_every_ticks: every,
        })?;
    }
    Ok(arm)
}

fn lossy_run(config: &SystemConfig, every: u64) -> anyhow::Result<Arm> {
    let options = ArmOptions {
        record: true,
        ..ArmOptions::real_time()
    };
    let mut arm = lossy_set_up(config, &options, &[0, 1, 2, 3], every, 1, LOSS_TO_TICK)?;
    // A run that stops (a latched fault: the design alone leaves the sensor's range at
    // every 5th sample) ends early; what it recorded is what is judged.
    let _ = arm.run_to_tick(LOSS_TO_TICK);
    Ok(arm)
}

fn joints(arm: &Arm) -> anyhow::Result<Vec<LossyJoint>> {
    let record: &ArmRecord = arm.record().context("the arm kept no record")?;
    (0..record.rows.len())
        .map(|j| {
            let rows: Vec<_> = record.rows[j]
                .iter()
                .filter(|r| r.tick >= SETTLED_TICK)
                .collect();
            let n = rows.len().max(1) as f64;
            let core = arm.agent(j).context("an agent")?.core();
            Ok(LossyJoint {
                worst_1s_p2p_nm: (SETTLED_TICK..LOSS_TO_TICK)
                    .step_by(1000)
                    .map(|t| record.tau_s_p2p_nm(j, t, t + 1000))
                    .fold(0.0, f64::max),
                mean_tau_l_nm: rows.iter().map(|r| r.tau_l_nm).sum::<f64>() / n,
                rms_tau_l_nm: (rows.iter().map(|r| r.tau_l_nm.powi(2)).sum::<f64>() / n).sqrt(),
                torque_limited_steps: core.counters().torque_limited_steps,
                out_of_range_tick: record.out_of_range_tick[j],
            })
        })
        .collect()
}

/// Every `k` from 1 (no loss) to 5, with the design alone (no actuator falls back) and
/// with the shipped configuration.
pub fn lost_samples(config: &SystemConfig) -> anyhow::Result<LostSamplesStudy> {
    let mut alone_config = config.clone();
    for actuator in alone_config.actuators.values_mut() {
        actuator.late_sample_fallback = None;
    }
    let mut cases = Vec::new();
    let mut j4_every_4th = Vec::new();
    for every in 1..=5 {
        let alone = lossy_run(&alone_config, every)?;
        let shipped = lossy_run(config, every)?;
        if every == 4 {
            let a = alone.record().context("no record")?;
            let s = shipped.record().context("no record")?;
            let j4 = 3;
            j4_every_4th = s.rows[j4]
                .iter()
                .step_by(5)
                .map(|r| {
                    let alone_tau_s = a.rows[j4]
                        .get(r.tick as usize)
                        .map_or(f64::NAN, |x| x.tau_s_nm);
                    (r.tick as f64 * 1e-3, alone_tau_s, r.tau_s_nm)
                })
                .collect();
        }
        cases.push(LossyCase {
            every,
            design_alone: joints(&alone)?,
            with_fallback: joints(&shipped)?,
        });
    }
    Ok(LostSamplesStudy {
        cases,
        j4_every_4th,
    })
}
