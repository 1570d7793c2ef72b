//! Lost sensor samples on the supervised arm, in process and deterministic
//! (`rehabexos_tests::arm_lockstep`): a joint whose agent sees only every `k`-th sample,
//! the others lost (a loaded machine, a slow link; the agent skips to the newest sample),
//! with 0-2 periods of loop delay on top.
//!
//! Found (netns_faults under a full suite's load: J1, behind its relay, oscillated from
//! start-up until it left its 120 Nm sensor range): an agent that took a gap of `k`
//! periods for one went into a 100-200 Nm peak-to-peak limit cycle on J1 from `k = 3`
//! (every 2nd sample with 2 periods of delay: 6 Nm). Its filter's rate and disturbance
//! estimates came out `k` times wrong. The agent now predicts the estimate through the
//! ticks it did not see with the torque the plant held (`Regulator::predict_missed`).
//!
//! Found, not fixed: the gains stay those designed for one period, and a joint that sees
//! only every third sample runs them with the torque held three periods. J4 then builds
//! a bounded 80-100 Nm peak-to-peak cycle over about 5 s (every joint lossy, or J4 alone;
//! 1 period of delay); J1-J3 stay within 1-5 Nm. Every second sample is fine on every
//! joint. A design for the period actually seen (a gain table over 1-5 periods) would be
//! the remedy.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use protocol::SystemConfig;
use rehabexos_tests::arm_lockstep::{ArmRun, ArmRunSpec, LinkFault, run_arm};

const FROM: u64 = 1000;
const UNTIL: u64 = 4000;

fn lossy_run(joints: &[usize], every: u64, delay_periods: u64) -> ArmRun {
    let mut spec = ArmRunSpec::new("arm-hold", 4.0);
    spec.command_delay_periods = vec![delay_periods; 4];
    for &joint in joints {
        spec.link_faults.push(LinkFault {
            joint,
            from_tick: FROM,
            until_tick: UNTIL,
            sample_delay_ticks: 0,
            command_delay_ticks: 0,
            sample_every_ticks: every,
        });
    }
    run_arm(&spec, &SystemConfig::embedded().unwrap()).unwrap()
}

/// The largest peak-to-peak `tau_s` over the 0.5 s windows of the lossy stretch.
fn worst_p2p_nm(run: &ArmRun, joint: usize) -> f64 {
    (FROM..UNTIL)
        .step_by(500)
        .map(|t| run.tau_s_p2p_nm(joint, t, t + 500))
        .fold(0.0, f64::max)
}

#[test]
fn a_joint_that_sees_every_kth_sample_stays_steady() {
    // Without any loss the same windows measure 0.5-1.3 Nm peak to peak on J1.
    let clean = lossy_run(&[], 1, 0);
    let clean_p2p = worst_p2p_nm(&clean, 0);
    eprintln!("no loss: J1 worst p2p {clean_p2p:.2} Nm");
    for every in [2, 3, 5] {
        for delay in [0, 2] {
            let run = lossy_run(&[0], every, delay);
            let p2p = worst_p2p_nm(&run, 0);
            eprintln!("J1 sees every {every}th sample, delay {delay}: worst p2p {p2p:.2} Nm");
            assert_eq!(
                run.out_of_range_tick,
                vec![None; 4],
                "every {every}, delay {delay}"
            );
            let mode = run.rows[0].last().unwrap().mode;
            assert_eq!(
                mode,
                joint_agent::AgentMode::Running,
                "every {every}, delay {delay}"
            );
            assert!(
                p2p < 5.0,
                "J1 every {every}th sample, delay {delay}: {p2p:.1} Nm peak to peak"
            );
        }
    }
}

#[test]
fn every_joint_seeing_every_second_sample_stays_steady() {
    let clean = lossy_run(&[], 1, 1);
    for (j, name) in clean.joints.iter().enumerate() {
        eprintln!(
            "no loss {name}: worst p2p {:.2} Nm",
            worst_p2p_nm(&clean, j)
        );
    }
    let run = lossy_run(&[0, 1, 2, 3], 2, 1);
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    for (j, name) in run.joints.iter().enumerate() {
        let p2p = worst_p2p_nm(&run, j);
        let windows: Vec<String> = (FROM..UNTIL)
            .step_by(500)
            .map(|t| format!("{:.1}", run.tau_s_p2p_nm(j, t, t + 500)))
            .collect();
        eprintln!(
            "{name}: worst p2p {p2p:.2} Nm (0.5 s windows: {})",
            windows.join(" ")
        );
        assert_eq!(
            run.rows[j].last().unwrap().mode,
            joint_agent::AgentMode::Running,
            "{name}"
        );
        assert!(p2p < 5.0, "{name}: {p2p:.1} Nm peak to peak");
    }
}
