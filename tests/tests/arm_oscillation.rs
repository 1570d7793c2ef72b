//! J1's growing 19 Hz oscillation after a reset on the supervised arm (first seen in a
//! relayed multi-process run, docs/findings.md), reproduced in process and
//! deterministically (`rehabexos_tests::arm_lockstep`), and the design that removes it.
//!
//! Cause: J1 was designed for its lightest link inertia (0.17 kg m^2), but in arm-hold's
//! pose it sees about 1.08 (M11; 0.70 with every other joint free). Against that the
//! light design's loop is barely damped at 18.6 Hz (spectral radius 0.995), and a loop
//! delay of 2 periods with friction compensation (the motor velocity sits in the steep
//! part of the friction curve while the user pushes) makes it grow; the reset's kick
//! gets it there quickly. Neither J4's torque-off nor the reset alone does it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use protocol::SystemConfig;
use rehabexos_tests::arm_lockstep::{ArmRun, ArmRunSpec, LinkFault, run_arm};

fn config() -> SystemConfig {
    SystemConfig::embedded().unwrap()
}

fn report(name: &str, run: &ArmRun, from: u64, to: u64) {
    let mut line = format!("{name}: J1 p2p tau_s per 100 ms from {from}:");
    let mut t = from;
    while t < to {
        line.push_str(&format!(" {:.1}", run.tau_s_p2p_nm(0, t, t + 100)));
        t += 100;
    }
    eprintln!("{line}; out of range: {:?}", run.out_of_range_tick);
}

const J1: usize = 0;
const J4: usize = 3;

/// The relay run's timeline: J1's link 30 ms late each way from 5.10 s (J1 torque off),
/// the delay lifted at 5.45 s, reset at 5.532 s; J4's samples stall from 5.56 s (J4
/// torque off at about 5.58 s, protective stop).
fn relay_timeline(spec: &mut ArmRunSpec, j1_off: bool, j4_off: bool) {
    if j1_off {
        spec.link_faults.push(LinkFault {
            joint: J1,
            from_tick: 5100,
            until_tick: 5450,
            sample_delay_ticks: 30,
            command_delay_ticks: 30,
            sample_every_ticks: 1,
        });
        spec.reset_ticks.push(5532);
    }
    if j4_off {
        spec.link_faults.push(LinkFault {
            joint: J4,
            from_tick: 5560,
            until_tick: 8000,
            sample_delay_ticks: 10_000,
            command_delay_ticks: 0,
            sample_every_ticks: 1,
        });
    }
}

fn env_f64(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// `CASE=name J1OFF=1 J4OFF=1 DELAY=n FRICTION=0 DESIGN_JL=x DURATION=s`.
#[test]
#[ignore]
fn explore() {
    let flag = |n: &str| std::env::var(n).is_ok_and(|v| v == "1");
    let mut spec = ArmRunSpec::new("arm-hold", env_f64("DURATION").unwrap_or(7.5));
    relay_timeline(&mut spec, flag("J1OFF"), flag("J4OFF"));
    spec.command_delay_periods = vec![env_f64("DELAY").unwrap_or(0.0) as u64, 0, 0, 0];
    spec.design_jl_kg_m2 = vec![env_f64("DESIGN_JL"), None, None, None];
    spec.friction_model = vec![env_f64("FRICTION").map(|v| v != 0.0), None, None, None];
    let run = run_arm(&spec, &config()).unwrap();
    let name = std::env::var("CASE").unwrap_or_default();
    let to = (spec.duration_s * 1000.0) as u64;
    report(&name, &run, 4500, to);
    if let Ok(path) = std::env::var("CSV") {
        let mut out = String::from("tick,joint,tau_s,tau_g,tau_l,theta_l,theta_m,tau_m,mode\n");
        for (j, rows) in run.rows.iter().enumerate() {
            for r in rows {
                out.push_str(&format!(
                    "{},{},{},{},{},{},{},{},{:?}\n",
                    r.tick,
                    j,
                    r.tau_s_nm,
                    r.tau_g_nm,
                    r.tau_l_nm,
                    r.theta_l_rad,
                    r.theta_m_rad,
                    r.tau_m_applied_nm,
                    r.mode
                ));
            }
        }
        std::fs::write(path, out).unwrap();
    }
}

/// The relay run's conditions with a 2-period loop delay on J1.
fn delayed_relay_run(design_jl_kg_m2: Option<f64>, delay_periods: u64) -> ArmRun {
    let mut spec = ArmRunSpec::new("arm-hold", 7.5);
    relay_timeline(&mut spec, true, true);
    spec.command_delay_periods = vec![delay_periods, 0, 0, 0];
    spec.design_jl_kg_m2 = vec![design_jl_kg_m2, None, None, None];
    run_arm(&spec, &config()).unwrap()
}

#[test]
fn j1_light_design_grows_out_of_range_after_the_reset_with_a_loop_delay() {
    // The finding, reproduced: designed for 0.17 kg m^2, J1 leaves its sensor range
    // about 1.1 s after the reset (the relay run: 1.3 s).
    let run = delayed_relay_run(Some(0.17), 2);
    report("design 0.17, delay 2", &run, 5500, 7500);
    let tick = run.out_of_range_tick[J1].expect("J1 should have grown out of range");
    assert!((5600..7000).contains(&tick), "out of range at {tick}");
}

#[test]
fn j1_shipped_design_settles_after_the_reset_with_a_loop_delay() {
    for delay in [2, 3] {
        let run = delayed_relay_run(None, delay);
        report(&format!("shipped design, delay {delay}"), &run, 5500, 7500);
        assert_eq!(run.out_of_range_tick, vec![None; 4], "delay {delay}");
        // Settled: the last half second is as quiet as before the faults.
        let late = run.tau_s_p2p_nm(J1, 7000, 7500);
        assert!(
            late < 3.0,
            "delay {delay}: J1 p2p {late:.1} Nm in the last 0.5 s"
        );
    }
}

#[test]
fn j1_shipped_design_is_stable_over_its_inertia_range_with_delay() {
    use joint_agent::analysis::{StateSource, closed_loop_radius};
    use joint_agent::{AgentCore, AgentParams, JointModel};
    let cfg = config();
    let regulator_for = |jl: Option<f64>| {
        let mut actuator = cfg.joint_design_actuator("J1").unwrap();
        if let Some(jl) = jl {
            actuator.jl_kg_m2 = jl;
        }
        let params = AgentParams {
            friction_model: true,
            ..AgentParams::new("J1".parse().unwrap())
        };
        (AgentCore::new(&actuator, params).unwrap(), actuator)
    };
    let (shipped, actuator) = regulator_for(None);
    let (light, _) = regulator_for(Some(0.17));
    // J1's M11 over the arm's range (config comment): 0.170 .. 1.710 kg m^2.
    let mut worst: f64 = 0.0;
    for i in 0..=20 {
        let jl = 0.17 + (1.71 - 0.17) * f64::from(i) / 20.0;
        let plant = JointModel::new(
            actuator.jm_kg_m2,
            jl,
            actuator.k_nm_per_rad,
            actuator.c_nms_per_rad,
        )
        .unwrap();
        for d in 0..=3 {
            let r = closed_loop_radius(shipped.regulator(), &plant, d, StateSource::Estimated);
            worst = worst.max(r);
            assert!(
                r < 0.985,
                "shipped design: Jl {jl:.3}, delay {d}: radius {r:.4}"
            );
        }
    }
    eprintln!("shipped J1 design: worst radius {worst:.4} over 0.17..1.71 kg m^2, 0..3 periods");
    let nominal = JointModel::from_actuator(&actuator).unwrap();
    for (name, plant) in joint_agent::analysis::environments(&nominal).unwrap() {
        let margin = joint_agent::analysis::delay_margin_periods(
            shipped.regulator(),
            &plant,
            StateSource::Estimated,
            10,
        );
        eprintln!("shipped J1 design against the {name}: delay margin {margin:?} periods");
        assert!(margin.is_some_and(|m| m >= 2), "{name}: {margin:?}");
    }
    let heavy = JointModel::new(
        actuator.jm_kg_m2,
        1.71,
        actuator.k_nm_per_rad,
        actuator.c_nms_per_rad,
    )
    .unwrap();
    let r = closed_loop_radius(light.regulator(), &heavy, 0, StateSource::Estimated);
    assert!(r > 1.0, "the light design at 1.71 kg m^2: radius {r:.4}");
}
