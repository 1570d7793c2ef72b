//! The distributed loop against the in-memory one: sim-plant and a joint-agent as real
//! processes over Zenoh on free loopback ports, in lockstep, must produce the same
//! trajectory as the same nodes on the in-memory driver (`exo-lab scenario`,
//! `rehabexos_tests::study`) for the same seed, bit for bit: the same nodes fed the same
//! samples (f64 survives postcard exactly), the same plant; Zenoh changes nothing. That
//! holds for the paper's three setpoint laws as well: the agent's link-acceleration
//! estimate runs on the encoder angles it receives, and the interaction loop reads the
//! rig's handle sensor the plant publishes (the same noise stream as the in-memory run's).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::Duration;

use joint_agent::Law;
use joint_agent::shaping::Shaping;
use protocol::SystemConfig;
use protocol::status::plant::RunSummary;
use rehabexos_tests::procs::{Proc, binary, free_port};
use rehabexos_tests::study::{RunSpec, TraceRow, measure, run};
use rehabexos_tests::system::{agent_summary, summary_line, typed};

struct PlantRow {
    tick: u64,
    tau_s_true_nm: f64,
    tau_m_cmd_nm: f64,
}

fn read_plant_csv(path: &std::path::Path) -> Vec<PlantRow> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (tick, tau_s, tau_m) = (col("tick"), col("tau_s_true_nm"), col("tau_m_cmd_nm"));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            PlantRow {
                tick: f[tick].parse().unwrap(),
                tau_s_true_nm: f[tau_s].parse().unwrap(),
                tau_m_cmd_nm: f[tau_m].parse().unwrap(),
            }
        })
        .collect()
}

fn rig_jl_kg_m2() -> String {
    let config = SystemConfig::embedded().unwrap();
    config.actuator("ag1").unwrap().jl_kg_m2.to_string()
}

/// The `--shaping` flag for a law.
fn shaping_flag(shaping: Shaping) -> String {
    match shaping {
        Shaping::Simple => String::from("simple"),
        Shaping::Acceleration { jl_kg_m2 } => format!("acceleration:{jl_kg_m2}"),
        Shaping::InteractionLoop { k_tau_l } => format!("interaction-loop:{k_tau_l}"),
    }
}

fn distributed_matches_in_memory(
    scenario: &str,
    friction_model: bool,
    seed: u64,
    shaping: Shaping,
) {
    let duration_s = 3.0;
    let ticks = 3000;
    let dir = std::env::temp_dir().join(format!(
        "rehabexos-dist-{scenario}-{}-{}",
        shaping.name(),
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("plant.csv");
    let port = free_port();
    let hub = format!("tcp/127.0.0.1:{port}");
    // A prefix of our own, so concurrent tests never hear each other.
    let prefix = format!("rxtest{port}");

    let mut plant = Command::new(binary("sim-plant"));
    plant
        .args([
            "run",
            "--scenario",
            scenario,
            "--timing",
            "lockstep",
            "--summary",
        ])
        .args([
            "--seed",
            &seed.to_string(),
            "--duration",
            &duration_s.to_string(),
        ])
        .args([
            "-l",
            &hub,
            "--prefix",
            &prefix,
            "--lockstep-timeout-ms",
            "5000",
        ])
        .arg("--trace-csv")
        .arg(&csv);
    let plant = Proc::spawn("sim-plant", plant);
    let mut agent = Command::new(binary("joint-agent"));
    agent
        .args([
            "run",
            "--joint",
            "J1",
            "--timing",
            "lockstep",
            "--setpoint",
            "paper",
        ])
        // The rig's link, as the in-memory run's agent believes.
        .args(["--jl", &rig_jl_kg_m2()])
        .args([
            "--law",
            "jtf1",
            "-e",
            &hub,
            "--prefix",
            &prefix,
            "--summary",
        ])
        .args(["--max-samples", &ticks.to_string()])
        .args(["--shaping", &shaping_flag(shaping)]);
    if friction_model {
        agent.arg("--friction-model");
    }
    let agent = Proc::spawn("joint-agent", agent);

    let (status, out, err) = plant.wait(Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.success()),
        "sim-plant failed: {err}"
    );
    let line = summary_line(&out).unwrap_or_else(|| panic!("sim-plant printed no summary: {err}"));
    let summary: RunSummary = typed("the plant's summary", &line);
    assert_eq!(summary.ticks, ticks, "{line}");
    assert_eq!(summary.joints[0].counters.misses, 0, "{line}");
    let (_, agent_out, agent_err) = agent.wait(Duration::from_secs(30));
    if shaping.needs_interaction_sensor() {
        let line = summary_line(&agent_out)
            .unwrap_or_else(|| panic!("the agent printed no summary: {agent_err}"));
        let agent = agent_summary(&line).core;
        // Every step had its tick's handle-sensor sample.
        assert_eq!(agent.counters.interactions, ticks, "{line}\n{agent_err}");
        assert_eq!(
            agent.faults.get("StaleInteractionSensor").copied(),
            Some(0),
            "{line}"
        );
    }

    let mut spec = RunSpec::new(scenario, Law::Jtf1);
    spec.seed = seed;
    spec.duration_s = Some(duration_s);
    spec.friction_model = Some(friction_model);
    spec.shaping = shaping;
    let local = run(&spec, &SystemConfig::embedded().unwrap()).unwrap();
    let remote = read_plant_csv(&csv);
    assert_eq!(remote.len(), local.trace.len(), "agent: {agent_err}");
    for (i, (r, l)) in remote.iter().zip(&local.trace).enumerate() {
        assert_eq!(r.tick, i as u64);
        assert_eq!(
            r.tau_s_true_nm.to_bits(),
            l.tau_s_nm.to_bits(),
            "tick {i}: tau_s {} (distributed) vs {} (in memory)",
            r.tau_s_true_nm,
            l.tau_s_nm
        );
        assert_eq!(
            r.tau_m_cmd_nm.to_bits(),
            l.tau_m_nm.to_bits(),
            "tick {i}: tau_m"
        );
    }
    // Hence the same tracking figures.
    let rows: Vec<TraceRow> = remote
        .iter()
        .zip(&local.trace)
        .map(|(r, l)| TraceRow {
            tau_s_nm: r.tau_s_true_nm,
            error_nm: r.tau_s_true_nm - l.tau_s_d_nm,
            ..*l
        })
        .collect();
    let a = measure(&rows, spec.metrics_from_s, false);
    assert_eq!(a.max_abs_error_nm, local.metrics.max_abs_error_nm);
    assert_eq!(a.rms_error_nm, local.metrics.rms_error_nm);
    eprintln!(
        "{scenario} ({}): distributed == in memory, max |e| {:.4} Nm, max interaction error {:.4} Nm",
        shaping_flag(shaping),
        a.max_abs_error_nm,
        a.max_abs_interaction_error_nm
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn fig7_distributed_lockstep_equals_in_memory() {
    distributed_matches_in_memory("fig7", false, 1, Shaping::Simple);
}

#[test]
fn fig8_distributed_lockstep_equals_in_memory() {
    distributed_matches_in_memory("fig8", true, 5, Shaping::Simple);
}

/// The paper's outer interaction-torque loop, selected per joint in the agent, on the
/// rig's handle sensor over Zenoh.
#[test]
fn fig8_interaction_loop_distributed_equals_in_memory() {
    distributed_matches_in_memory("fig8", true, 5, Shaping::InteractionLoop { k_tau_l: 3.0 });
}

/// The link-acceleration law in the agent, with a tenth of the rig's link inertia (the
/// full inertia is unstable with a lagging acceleration estimate: exo-lab reproduce).
#[test]
fn fig8_acceleration_law_distributed_equals_in_memory() {
    distributed_matches_in_memory("fig8", true, 5, Shaping::Acceleration { jl_kg_m2: 0.07 });
}
