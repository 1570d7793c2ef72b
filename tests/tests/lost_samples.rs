//! Lost and late sensor samples on the supervised arm: the real nodes (plant, four agents,
//! supervisor) in real time on the in-memory driver's simulated clock, deterministic
//! (`rehabexos_tests::nodes::Arm`): a joint whose agent sees only every `k`-th sample, the
//! others lost on its sensor link (a loaded machine, a slow link), with 0-2 periods of
//! loop delay on top; and J1's links jittered as a loaded relay delays them.
//!
//! Found (netns_faults under a full suite's load: J1, behind its relay, oscillated from
//! start-up until it left its 120 Nm sensor range): an agent that took a gap of `k`
//! periods for one went into a 100-200 Nm peak-to-peak limit cycle on J1 from `k = 3`
//! (every 2nd sample with 2 periods of delay: 6 Nm). Its filter's rate and disturbance
//! estimates came out `k` times wrong. The agent now predicts the estimate through the
//! ticks it did not see with the torque the plant held (`Regulator::predict_missed`).
//!
//! Found: the gains stay those designed for one period, and a joint that sees only every
//! third sample runs them with the torque held three periods. With the design alone J4
//! builds a cycle that grows to 80-100 Nm peak to peak over 5-9 s (every 4th sample: into
//! its torque limit; every 5th: out of its sensor range), dragging J2 and J1 with it. The
//! agents now watch how many periods their samples miss and fall back to a slower law
//! while the gaps last (`joint_agent::fallback`), a law that keeps the nominal one's static
//! accuracy: within a few Nm at every `k` up to 5, no torque limit reached, the static
//! transparency error back to its no-loss value within a second up to `k` = 4.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::AgentMode;
use protocol::SystemConfig;
use protocol::status::supervisor::SupervisorMode;
use rehabexos_tests::nodes::{Arm, ArmOptions, ArmRecord, JointLinkFault, on_actuator_tuning};
use rehabexos_tests::reproduce::lossy;

const FROM: u64 = lossy::LOSS_FROM_TICK;
const UNTIL: u64 = 4000;

/// Four seconds of arm-hold, the joints in `joints` seeing every `every`-th sample from
/// `FROM` to `UNTIL`, every joint with `delay_periods` of loop delay.
fn lossy_run(joints: &[usize], every: u64, delay_periods: u64) -> Arm {
    let config = SystemConfig::embedded().unwrap();
    let mut arm = lossy_set_up(&config, joints, every, delay_periods, UNTIL);
    arm.run_to_tick(UNTIL).unwrap();
    // The set-up: of the 3000 samples each lossy joint was sent in the stretch, all but
    // every `every`-th were lost, and nothing else.
    let lost_per_joint = if every > 1 {
        (UNTIL - FROM) - (UNTIL - FROM).div_ceil(every)
    } else {
        0
    };
    assert_eq!(
        arm.driver.counters.dropped_by_faults,
        lost_per_joint * joints.len() as u64,
        "every {every}, joints {joints:?}"
    );
    arm
}

/// `config`'s arm in arm-hold, recorded, planned to `until`: every joint with
/// `delay_periods` of loop delay, the joints in `joints` seeing every `every`-th sample
/// from `FROM` to `until`. Not run yet.
fn lossy_set_up(
    config: &SystemConfig,
    joints: &[usize],
    every: u64,
    delay_periods: u64,
    until: u64,
) -> Arm {
    let options = ArmOptions {
        record: true,
        ..ArmOptions::real_time()
    };
    lossy::lossy_set_up(config, &options, joints, every, delay_periods, until).unwrap()
}

fn record(arm: &Arm) -> &ArmRecord {
    arm.record().unwrap()
}

/// The largest peak-to-peak `tau_s` over the 0.5 s windows of the lossy stretch.
fn worst_p2p_nm(run: &ArmRecord, joint: usize) -> f64 {
    (FROM..UNTIL)
        .step_by(500)
        .map(|t| run.tau_s_p2p_nm(joint, t, t + 500))
        .fold(0.0, f64::max)
}

/// Nothing stopped: every agent running without a latched fault, the supervisor running
/// with no detection.
fn assert_undisturbed(arm: &Arm, what: &str) {
    for i in 0..arm.agents.len() {
        let agent = arm.agent(i).unwrap().core();
        assert_eq!(agent.mode(), AgentMode::Running, "{what}: agent {i}");
        assert!(
            agent.faults_latched().is_empty(),
            "{what}: agent {i} latched {}",
            agent.faults_latched()
        );
    }
    let status = arm.supervisor().unwrap().status();
    assert_eq!(
        status.mode,
        SupervisorMode::Running,
        "{what}: {:?}",
        status.causes
    );
    assert!(
        status.detections.is_empty(),
        "{what}: {:?}",
        status.detections
    );
}

#[test]
fn a_joint_that_sees_every_kth_sample_stays_steady() {
    // Without any loss the same windows measure about 1.3 Nm peak to peak on J1.
    let clean = lossy_run(&[], 1, 0);
    let clean_p2p = worst_p2p_nm(record(&clean), 0);
    eprintln!("no loss: J1 worst p2p {clean_p2p:.2} Nm");
    assert_undisturbed(&clean, "no loss");
    for every in [2, 3, 5] {
        for delay in [0, 2] {
            let arm = lossy_run(&[0], every, delay);
            let run = record(&arm);
            let p2p = worst_p2p_nm(run, 0);
            eprintln!("J1 sees every {every}th sample, delay {delay}: worst p2p {p2p:.2} Nm");
            let what = format!("every {every}, delay {delay}");
            assert_eq!(run.out_of_range_tick, vec![None; 4], "{what}");
            assert_undisturbed(&arm, &what);
            // The agent stepped on what it was sent and on nothing else.
            let samples = arm.agent(0).unwrap().core().counters().samples;
            let expected = FROM + (UNTIL - FROM).div_ceil(every);
            assert!(
                (expected - 2..=expected).contains(&samples),
                "{what}: J1 stepped {samples} samples, sent {expected}"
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
    for (j, name) in record(&clean).joints.iter().enumerate() {
        eprintln!(
            "no loss {name}: worst p2p {:.2} Nm",
            worst_p2p_nm(record(&clean), j)
        );
    }
    let arm = lossy_run(&[0, 1, 2, 3], 2, 1);
    let run = record(&arm);
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    assert_undisturbed(&arm, "every joint every 2nd sample");
    for (j, name) in run.joints.iter().enumerate() {
        let p2p = worst_p2p_nm(run, j);
        let windows: Vec<String> = (FROM..UNTIL)
            .step_by(500)
            .map(|t| format!("{:.1}", run.tau_s_p2p_nm(j, t, t + 500)))
            .collect();
        eprintln!(
            "{name}: worst p2p {p2p:.2} Nm (0.5 s windows: {})",
            windows.join(" ")
        );
        assert!(p2p < 5.0, "{name}: {p2p:.1} Nm peak to peak");
    }
}

/// J1's sensor and command links as a loaded relay makes them from `FROM` to `until`:
/// each sample and each command takes up to `jitter_ns` more, drawn at random (seeded);
/// the links stay in order, so late ones come out together and the agent steps on the
/// newest. The run goes on to `to`.
fn jittered_j1(config: &SystemConfig, jitter_ns: u64, until: u64, to: u64) -> Arm {
    let options = ArmOptions {
        record: true,
        ..ArmOptions::real_time()
    };
    let mut arm = Arm::with_options(config, "arm-hold", 1, to as f64 / 1000.0, &options).unwrap();
    arm.fault_link(&JointLinkFault {
        joint: 0,
        from_tick: FROM,
        until_tick: until,
        sample_delay_ticks: 0,
        sample_jitter_ns: jitter_ns,
        command_delay_ticks: 0,
        command_jitter_ns: jitter_ns,
        sample_every_ticks: 0,
    })
    .unwrap();
    // A run that stops (a latched fault) ends early; what it recorded is what is judged.
    let _ = arm.run_to_tick(to);
    arm
}

/// Up to 3 ms of jitter both ways costs J1 little: the shipped design's margin at work.
#[test]
fn j1_with_its_samples_and_commands_jittered_by_3_ms_stays_steady() {
    const TO: u64 = 4000;
    let arm = jittered_j1(&SystemConfig::embedded().unwrap(), 3_000_000, TO, TO);
    let run = record(&arm);
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    assert_undisturbed(&arm, "J1 jittered by 3 ms");
    // The jitter reached the agent: bunched samples, of which it stepped on the newest.
    let samples = arm.agent(0).unwrap().core().counters().samples;
    assert!(
        (FROM + 500..TO - 200).contains(&samples),
        "J1 stepped {samples} of {TO} samples"
    );
    let p2p = worst_p2p_nm(run, 0);
    eprintln!(
        "J1 jittered by up to 3 ms both ways: {samples} samples stepped, worst p2p {p2p:.2} Nm"
    );
    assert!(p2p < 5.0, "J1 jittered: {p2p:.1} Nm peak to peak");
}

/// The relayed-delay test's failures at load 2 (J1 diverging at its torsion mode, about
/// 18 Hz, until `SensorOutOfRange`; its samples 1-5 ms old at its step, about 60 % of
/// them stepped on). Up to 6 ms of jitter both ways does the same here with the design
/// alone (`q1` 500) on the actuators' tuning; with J3 and J4 on their own it grows more
/// slowly but still swings tens of Nm. With the shipped configuration the agent falls back to its slower law (`q1`
/// 50) while the samples come bunched, holds J1 within a few Nm, and returns to the
/// design once they come on time again.
#[test]
fn j1_jittered_by_6_ms_falls_back_to_the_slower_law_holds_and_returns() {
    const UNTIL: u64 = 5000;
    const TO: u64 = 8000;
    let alone = jittered_j1(&design_alone_on_actuator_tuning(), 6_000_000, UNTIL, UNTIL);
    let run = record(&alone);
    let diverged_at = run.out_of_range_tick[0];
    eprintln!(
        "q1 500 alone on the actuators' tuning, J1 jittered by 6 ms: out of its sensor range \
         at tick {diverged_at:?}"
    );
    assert!(
        diverged_at.is_some_and(|t| t > FROM),
        "the design alone no longer diverges under 6 ms of jitter: {diverged_at:?}"
    );
    // With J3 and J4 on their own tuning it grows more slowly (still in range at 5 s)
    // but still swings: the fallback law is still needed.
    let alone = jittered_j1(&design_alone(), 6_000_000, UNTIL, UNTIL);
    let run = record(&alone);
    let p2p = (FROM..UNTIL)
        .step_by(500)
        .map(|t| run.tau_s_p2p_nm(0, t, t + 500))
        .fold(0.0, f64::max);
    eprintln!("q1 500 alone, shipped J3 and J4, J1 jittered by 6 ms: worst p2p {p2p:.2} Nm");
    assert!(
        p2p > 20.0,
        "J1 jittered by 6 ms, design alone: only {p2p:.1} Nm"
    );

    let shipped = jittered_j1(&SystemConfig::embedded().unwrap(), 6_000_000, UNTIL, TO);
    let run = record(&shipped);
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    assert_undisturbed(&shipped, "shipped, J1 jittered by 6 ms");
    let p2p = (FROM..UNTIL)
        .step_by(500)
        .map(|t| run.tau_s_p2p_nm(0, t, t + 500))
        .fold(0.0, f64::max);
    let after = (UNTIL + 1500..TO)
        .step_by(500)
        .map(|t| run.tau_s_p2p_nm(0, t, t + 500))
        .fold(0.0, f64::max);
    let j1 = shipped.agent(0).unwrap().core();
    let late = j1.status().late_samples.unwrap();
    eprintln!(
        "shipped, J1 jittered by 6 ms: worst p2p {p2p:.2} Nm; after the jitter {after:.2} Nm; {late:?}"
    );
    assert!(p2p < 10.0, "J1 jittered by 6 ms: {p2p:.1} Nm peak to peak");
    assert!(
        after < 5.0,
        "J1 after the jitter: {after:.1} Nm peak to peak"
    );
    // One switch to the fallback law during the jitter and one back after it.
    assert_eq!((late.law.as_str(), late.switches), ("nominal", 2));
    // The other joints saw no gaps.
    for i in 1..4 {
        let other = shipped
            .agent(i)
            .unwrap()
            .core()
            .status()
            .late_samples
            .unwrap();
        assert_eq!(other.switches, 0, "agent {i}");
    }
}

/// `config`'s arm in arm-hold to `to`, every joint with one period of loop delay, the
/// joints in `joints` seeing every `every`-th sample from `FROM` on.
fn lossy_arm(config: &SystemConfig, joints: &[usize], every: u64, to: u64) -> Arm {
    let mut arm = lossy_set_up(config, joints, every, 1, to);
    // A run that stops (a latched fault) ends early; what it recorded is what is judged.
    let _ = arm.run_to_tick(to);
    arm
}

/// The config with no agent falling back: the design alone.
fn design_alone() -> SystemConfig {
    let mut config = SystemConfig::embedded().unwrap();
    for actuator in config.actuators.values_mut() {
        actuator.late_sample_fallback = None;
    }
    config
}

/// The design alone with every joint on its actuator's tuning, as the findings below
/// were made (J3 and J4 have their own since, stable against a clamped link).
fn design_alone_on_actuator_tuning() -> SystemConfig {
    on_actuator_tuning(&design_alone())
}

/// The mean and the rms of the true `tau_l` of `joint` over ticks `[from, to)`:
/// arm-hold's transparency error (the exercise asks for none), static and in all.
fn tau_l_mean_rms_nm(run: &ArmRecord, joint: usize, from: u64, to: u64) -> (f64, f64) {
    let tau_l: Vec<f64> = run.rows[joint]
        .iter()
        .filter(|r| r.tick >= from && r.tick < to)
        .map(|r| r.tau_l_nm)
        .collect();
    let n = tau_l.len().max(1) as f64;
    let mean = tau_l.iter().sum::<f64>() / n;
    let rms = (tau_l.iter().map(|t| t * t).sum::<f64>() / n).sqrt();
    (mean, rms)
}

/// The largest peak-to-peak `tau_s` of `joint` over the 1 s windows of `[from, to)`.
fn worst_1s_p2p_nm(run: &ArmRecord, joint: usize, from: u64, to: u64) -> f64 {
    (from..to)
        .step_by(1000)
        .map(|t| run.tau_s_p2p_nm(joint, t, t + 1000))
        .fold(0.0, f64::max)
}

/// J4 alone sees every third sample, every joint with one period of loop delay. With
/// the design alone on the actuator's tuning (gains for one period, the torque held
/// three) J4 builds a cycle that grows to 80-100 Nm peak to peak over 5-9 s; on J4's own
/// tuning (its faster disturbance estimate) the design alone holds it within a few Nm.
/// The shipped agent keeps that design (the gaps are regular: it falls back only while
/// they vary) and holds J4 within a few Nm, no torque limit reached.
#[test]
fn j4_seeing_every_third_sample_keeps_its_design_and_stays_within_a_few_nm() {
    const TO: u64 = 10_000;
    const SHIPPED_TO: u64 = 6000;
    let alone = lossy_arm(&design_alone_on_actuator_tuning(), &[3], 3, TO);
    let run = record(&alone);
    let grown = worst_1s_p2p_nm(run, 3, TO - 2000, TO);
    eprintln!(
        "design alone on the actuator's tuning, J4 every 3rd sample: worst p2p over the last \
         2 s {grown:.1} Nm"
    );
    assert!(
        grown > 30.0,
        "the design alone no longer cycles with J4 seeing every 3rd sample: {grown:.1} Nm"
    );
    let alone = lossy_arm(&design_alone(), &[3], 3, TO);
    let run = record(&alone);
    let held = worst_1s_p2p_nm(run, 3, TO - 2000, TO);
    eprintln!("design alone, J4's tuning, J4 every 3rd sample: worst p2p {held:.1} Nm");
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    assert!(
        held < 5.0,
        "J4 on its own tuning, design alone: {held:.1} Nm"
    );

    let shipped = lossy_arm(&SystemConfig::embedded().unwrap(), &[3], 3, SHIPPED_TO);
    let run = record(&shipped);
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    assert_undisturbed(&shipped, "shipped, J4 every 3rd sample");
    for (j, name) in run.joints.iter().enumerate() {
        let p2p = worst_1s_p2p_nm(run, j, FROM + 1000, SHIPPED_TO);
        eprintln!("shipped, J4 every 3rd sample: {name} worst p2p per 1 s {p2p:.2} Nm");
        assert!(p2p < 5.0, "{name}: {p2p:.1} Nm peak to peak");
        let limited = shipped
            .agent(j)
            .unwrap()
            .core()
            .counters()
            .torque_limited_steps;
        assert_eq!(limited, 0, "{name} reached its torque limit");
    }
    let j4 = shipped
        .agent(3)
        .unwrap()
        .core()
        .status()
        .late_samples
        .unwrap();
    // Regular gaps: the agent keeps its design, which holds them better than the
    // fallback law does.
    assert_eq!((j4.law.as_str(), j4.switches), ("nominal", 0), "{j4:?}");
}

/// Every joint seeing only every `k`-th sample (2-5) with one period of delay. On the
/// actuators' tuning the design alone held `k` = 2 and 3 but not 4 (J4 cycled into its
/// torque limit) or 5 (J4 left its sensor range); with J3's and J4's own tuning it holds
/// every `k`, and the shipped agents keep it (the gaps are regular, so no joint falls
/// back). Every joint stays within a few Nm, reaches no torque limit, and from a second
/// into the loss its static transparency error (the mean true `tau_l`) is within 0.1 Nm
/// of its no-loss one. Its rms is not: it grows to up to 3.2 times the no-loss rms at
/// every 5th sample (J3), short of the goal; the bound below guards what is reached.
#[test]
fn every_joint_seeing_every_kth_sample_with_a_period_of_delay_settles() {
    const TO: u64 = 5000;
    const SETTLED: u64 = FROM + 1000;
    let config = SystemConfig::embedded().unwrap();
    let clean = lossy_arm(&config, &[], 1, TO);
    let clean_tau_l: Vec<(f64, f64)> = (0..4)
        .map(|j| tau_l_mean_rms_nm(record(&clean), j, SETTLED, TO))
        .collect();
    eprintln!("no loss: tau_l (mean, rms) {clean_tau_l:.2?} Nm");
    for every in [2, 3, 4, 5] {
        let arm = lossy_arm(&config, &[0, 1, 2, 3], every, TO);
        let run = record(&arm);
        let what = format!("every joint every {every}th sample");
        assert_eq!(run.out_of_range_tick, vec![None; 4], "{what}");
        assert_undisturbed(&arm, &what);
        for (j, name) in run.joints.iter().enumerate() {
            let p2p = worst_1s_p2p_nm(run, j, SETTLED, TO);
            let (mean, rms) = tau_l_mean_rms_nm(run, j, SETTLED, TO);
            let (clean_mean, clean_rms) = clean_tau_l[j];
            let limited = arm.agent(j).unwrap().core().counters().torque_limited_steps;
            eprintln!(
                "{what}: {name} worst p2p per 1 s {p2p:.2} Nm, tau_l mean {mean:.2} rms {rms:.2} Nm \
                 (no loss {clean_mean:.2}, {clean_rms:.2})"
            );
            assert!(p2p < 5.0, "{what}: {name} {p2p:.1} Nm peak to peak");
            assert_eq!(limited, 0, "{what}: {name} reached its torque limit");
            assert!(
                (mean - clean_mean).abs() < 0.1,
                "{what}: {name} static tau_l error {mean:.2} Nm, {clean_mean:.2} without loss"
            );
            assert!(
                rms < 3.5 * clean_rms,
                "{what}: {name} tau_l rms {rms:.2} Nm, {clean_rms:.2} without loss"
            );
            let late = arm.agent(j).unwrap().core().status().late_samples.unwrap();
            assert_eq!(late.switches, 0, "{what}: {name} fell back on regular gaps");
        }
    }
}

/// The deflection filter weighs the encoders' reading about 100x the sensor's; fed one
/// sample in four it swung the held arm's J1 and J2 16-18 Nm peak to peak. Its agents now
/// read the sensor alone while their fallback law is in force: every joint on the
/// deflection filter (and the unit-static set-point gain) seeing every `k`-th sample
/// (2-5) with one period of delay stays within a few Nm, no torque limit reached, the
/// sensor-only filter in force while the loss lasts, the fused one before it.
#[test]
fn the_deflection_filter_reads_the_sensor_alone_while_samples_are_lost() {
    const TO: u64 = 5000;
    let config = SystemConfig::embedded().unwrap();
    for every in [2, 3, 4, 5] {
        let options = ArmOptions {
            record: true,
            filter: vec![Some(joint_agent::Filter::Deflection); 4],
            setpoint_gain: joint_agent::SetpointGain::UnitStatic,
            ..ArmOptions::real_time()
        };
        let mut arm = lossy::lossy_set_up(&config, &options, &[0, 1, 2, 3], every, 1, TO).unwrap();
        arm.run_to_tick(FROM - 10).unwrap();
        for j in 0..4 {
            let regulator = arm.agent(j).unwrap().core().regulator();
            assert!(!regulator.is_sensor_only() && regulator.deflection_weight() > 0.9);
        }
        let _ = arm.run_to_tick(TO);
        let run = record(&arm);
        let what = format!("deflection filter, every joint every {every}th sample");
        assert_eq!(run.out_of_range_tick, vec![None; 4], "{what}");
        assert_undisturbed(&arm, &what);
        for (j, name) in run.joints.iter().enumerate() {
            let p2p = worst_1s_p2p_nm(run, j, FROM + 1000, TO);
            let core = arm.agent(j).unwrap().core();
            eprintln!("{what}: {name} worst p2p per 1 s {p2p:.2} Nm");
            assert!(p2p < 5.0, "{what}: {name} {p2p:.1} Nm peak to peak");
            assert_eq!(core.counters().torque_limited_steps, 0, "{what}: {name}");
            assert!(core.regulator().is_sensor_only(), "{what}: {name}");
            assert_eq!(core.regulator().deflection_weight(), 0.0);
        }
    }
}
