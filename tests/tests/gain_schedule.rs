//! Gain scheduling on the pose (`joint-agent run --gain-schedule`, docs/control.md "Gain
//! scheduling on the pose"), on the supervised arm moving through its range: the real
//! plant, supervisor and agent nodes on the in-memory driver.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::SetpointGain;
use protocol::{JointId, Pacing, SystemConfig};
use rehabexos_tests::nodes::{Arm, ArmOptions};

const TICKS: u64 = 12_000;
/// Figures from here on (after the grip's ramp-in).
const FROM_TICK: u64 = 2000;

#[derive(Debug)]
struct JointRun {
    rms_tau_l_nm: f64,
    max_tau_l_nm: f64,
    /// Smallest and largest `M_ii(q)` over the run, kg m^2.
    inertia_range_kg_m2: (f64, f64),
    switches: u64,
    points_used: Vec<f64>,
    torque_limited_steps: u64,
    out_of_range: bool,
    faults_latched: protocol::Faults,
}

fn run(pacing: Pacing, gain_schedule: bool, delay_periods: u64) -> Vec<JointRun> {
    let config = SystemConfig::embedded().unwrap();
    let options = ArmOptions {
        pacing,
        record: true,
        gain_schedule,
        setpoint_gain: SetpointGain::Design,
        ..ArmOptions::lockstep()
    };
    let mut arm =
        Arm::with_options(&config, "arm-sweep", 3, TICKS as f64 / 1000.0, &options).unwrap();
    if delay_periods > 0 {
        for joint in 0..4 {
            arm.delay_commands(joint, delay_periods).unwrap();
        }
    }
    // Which design each agent runs, sampled every 100 ticks.
    let mut points: Vec<Vec<f64>> = vec![Vec::new(); 4];
    for chunk in 1..=TICKS / 100 {
        arm.run_to_tick(chunk * 100).unwrap();
        for (joint, seen) in points.iter_mut().enumerate() {
            let status = arm.agent(joint).unwrap().core().status();
            if let Some(jl) = status
                .gain_schedule
                .and_then(|s| s.design_link_inertia_kg_m2)
                && !seen.contains(&jl)
            {
                seen.push(jl);
            }
        }
    }
    let joints: Vec<JointId> = ["J1", "J2", "J3", "J4"]
        .iter()
        .map(|j| j.parse().unwrap())
        .collect();
    let model = supervisor::ExoModel::load_side(
        None,
        config.exoskeleton.side,
        &joints,
        &config.supervisor.clone().unwrap().passive_joint_angles_rad,
    )
    .unwrap();
    let record = arm.record().unwrap();
    let n_ticks = record.rows[0].len();
    let mut inertia: Vec<(f64, f64)> = vec![(f64::INFINITY, 0.0); 4];
    for tick in (FROM_TICK as usize..n_ticks).step_by(50) {
        let q: Vec<f64> = (0..4).map(|j| record.rows[j][tick].theta_l_rad).collect();
        for (range, m) in inertia
            .iter_mut()
            .zip(model.link_inertias_kg_m2(&q).unwrap())
        {
            *range = (range.0.min(m), range.1.max(m));
        }
    }
    (0..4)
        .map(|j| {
            let rows: Vec<_> = record.rows[j]
                .iter()
                .filter(|r| r.tick >= FROM_TICK)
                .collect();
            let n = rows.len() as f64;
            let core = arm.agent(j).unwrap().core();
            JointRun {
                rms_tau_l_nm: (rows.iter().map(|r| r.tau_l_nm.powi(2)).sum::<f64>() / n).sqrt(),
                max_tau_l_nm: rows.iter().fold(0.0, |m, r| m.max(r.tau_l_nm.abs())),
                inertia_range_kg_m2: inertia[j],
                switches: core.status().gain_schedule.map_or(0, |s| s.switches),
                points_used: points[j].clone(),
                torque_limited_steps: core.counters().torque_limited_steps,
                out_of_range: record.out_of_range_tick[j].is_some(),
                faults_latched: core.faults_latched(),
            }
        })
        .collect()
}

/// On the arm swinging through its range, in lockstep and in real time with one period
/// of loop delay: the scheduled agents switch through their tables as `M_ii(q)` moves
/// (J1 and J2 over several points), every joint stays stable and inside its sensor's
/// range, none reaches its torque limit, no fault is latched, and the transparency
/// error is the fixed designs' or better on every joint.
#[test]
fn the_scheduled_arm_stays_stable_through_every_switch_while_it_moves() {
    for (pacing, delay) in [(Pacing::Lockstep, 0), (Pacing::RealTime, 1)] {
        let fixed = run(pacing, false, delay);
        let scheduled = run(pacing, true, delay);
        for (j, (f, s)) in fixed.iter().zip(&scheduled).enumerate() {
            eprintln!(
                "{pacing:?} delay {delay}: J{}: M_ii {:.3}..{:.3} kg m^2; rms tau_l fixed {:.3} Nm, scheduled {:.3} Nm ({:.2}x); max {:.2} / {:.2} Nm; {} switches over points {:?}",
                j + 1,
                s.inertia_range_kg_m2.0,
                s.inertia_range_kg_m2.1,
                f.rms_tau_l_nm,
                s.rms_tau_l_nm,
                f.rms_tau_l_nm / s.rms_tau_l_nm,
                f.max_tau_l_nm,
                s.max_tau_l_nm,
                s.switches,
                s.points_used,
            );
        }
        for (j, s) in scheduled.iter().enumerate() {
            assert!(!s.out_of_range, "J{}: {s:?}", j + 1);
            assert_eq!(s.torque_limited_steps, 0, "J{}: {s:?}", j + 1);
            assert!(s.faults_latched.is_empty(), "J{}: {s:?}", j + 1);
        }
        // J1 and J2 have tables; both move through more than one of their points.
        for j in [0, 1] {
            assert!(
                scheduled[j].points_used.len() >= 2,
                "J{}: {:?}",
                j + 1,
                scheduled[j]
            );
            assert!(scheduled[j].switches >= 2, "J{}: {:?}", j + 1, scheduled[j]);
        }
        // J3 and J4 have none: they run their one design, as the fixed arm's.
        for j in [2, 3] {
            assert!(scheduled[j].points_used.is_empty());
        }
        for (j, (f, s)) in fixed.iter().zip(&scheduled).enumerate() {
            assert!(
                s.rms_tau_l_nm <= 1.05 * f.rms_tau_l_nm,
                "J{}: scheduled rms tau_l {:.3} against {:.3} Nm",
                j + 1,
                s.rms_tau_l_nm,
                f.rms_tau_l_nm
            );
        }
    }
}
