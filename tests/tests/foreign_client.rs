//! What a user sees with a foreign Zenoh client: sim-plant and a joint-agent run as real
//! processes in real time on a free loopback port, and the `eclipse-zenoh` Python client
//! (`tests/python/watch.py`, a peer of its own) subscribes to `rehabexos/**`, asks the
//! info queryables and lists the liveliness tokens. The test checks the JSON it reports:
//! both processes' JSON status arrived (announced as `application/json`) and parsed with
//! their fields, both info queryables answered JSON (the agent's with its gains k1..k4),
//! both liveliness tokens are listed, and the binary control traffic is visible with its
//! wire encoding. No timing is asserted: the system only has to be seen alive.
//!
//! Needs `python3` with the Zenoh client: `python3 -m pip install eclipse-zenoh==1.10.2`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use protocol::status::agent::AgentStatus;
use protocol::status::plant::{PlantStatus, RunState};
use protocol::{FrictionConfig, JointId, Keys, Pacing};
use rehabexos_tests::procs::{Proc, binary, free_port};
use serde::Deserialize;

const INSTALL: &str = "python3 -m pip install eclipse-zenoh==1.10.2";

/// How long the watcher subscribes, seconds (the plant runs 8 s of real time).
const WATCH_S: &str = "3";

fn watch_script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join("watch.py")
}

/// Fails the test with the install command if python3 or its `zenoh` module is missing.
fn require_python_zenoh() {
    let mut cmd = Command::new("python3");
    cmd.args([
        "-c",
        "import importlib.metadata as m, zenoh; print(m.version('eclipse-zenoh'))",
    ]);
    let (status, out, err) = Proc::spawn(
        &format!("python3 (install Python 3, then run: {INSTALL})"),
        cmd,
    )
    .wait(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| s.success()),
        "the zenoh Python module is missing or broken; install it with: {INSTALL}\n\
         python3 said: {}",
        err.trim()
    );
    eprintln!("eclipse-zenoh {}", out.trim());
}

/// How watch.py saw one key's samples announced.
#[derive(Debug, Deserialize)]
struct KeySeen {
    encoding: String,
}

/// One process's status as watch.py saw it: its key, how many samples, how they were
/// announced, and the last one as the process's document.
#[derive(Debug, Deserialize)]
struct StatusSeen<T> {
    key: String,
    count: u64,
    encoding: String,
    last: T,
}

#[derive(Debug, Deserialize)]
struct StatusesSeen {
    plant: StatusSeen<PlantStatus>,
    #[serde(rename = "J1")]
    j1: StatusSeen<AgentStatus>,
}

/// watch.py's digest of the plant's info answer (`summarise_info`).
#[derive(Debug, Deserialize)]
struct PlantInfoSeen {
    key: String,
    encoding: String,
    scenario: String,
    joints: Vec<String>,
    ticks_planned: u64,
}

/// watch.py's digest of an agent's info answer (`summarise_info`): the paper's gains
/// `k1`..`k4` among the rest.
#[derive(Debug, Deserialize)]
struct AgentInfoSeen {
    key: String,
    encoding: String,
    joint: String,
    law: String,
    friction_model: Option<FrictionConfig>,
    gains: BTreeMap<String, Option<f64>>,
}

#[derive(Debug, Deserialize)]
struct InfosSeen {
    plant: PlantInfoSeen,
    #[serde(rename = "J1")]
    j1: AgentInfoSeen,
}

/// The JSON line `tests/python/watch.py` prints: the parts this test reads.
#[derive(Debug, Deserialize)]
struct WatchReport {
    ok: bool,
    samples_total: u64,
    keys: BTreeMap<String, KeySeen>,
    plant_tick: Option<u64>,
    agent_modes: BTreeMap<String, Option<String>>,
    alive_before: Vec<String>,
    status: StatusesSeen,
    info: InfosSeen,
}

#[test]
fn python_client_sees_status_info_and_liveliness_of_plant_and_agent() {
    require_python_zenoh();
    let plant_bin = binary("sim-plant");
    let agent_bin = binary("joint-agent");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());

    let mut plant = Command::new(plant_bin);
    plant.args([
        "run",
        "--scenario",
        "fig8",
        "--timing",
        "realtime",
        "--duration",
        "8",
        "-l",
        &endpoint,
    ]);
    let plant = Proc::spawn("sim-plant", plant);

    let mut agent = Command::new(agent_bin);
    agent.args([
        "run",
        "--joint",
        "J1",
        "--setpoint",
        "paper",
        "--friction-model",
        // The rig's link (fig8), not the arm's.
        "--jl",
        &protocol::SystemConfig::embedded()
            .unwrap()
            .actuator("ag1")
            .unwrap()
            .jl_kg_m2
            .to_string(),
        "--timing",
        "realtime",
        "-e",
        &endpoint,
        "--duration",
        "12",
    ]);
    let agent = Proc::spawn("joint-agent", agent);

    let mut watch = Command::new("python3");
    watch
        .arg(watch_script())
        .args([&endpoint, WATCH_S, "--expect", "J1,plant", "--wait", "20"]);
    let (status, out, err) = Proc::spawn("watch.py", watch).wait(Duration::from_secs(120));

    // The watcher is done: stop the system and keep what it said, for the messages below.
    let (_, _, plant_err) = plant.wait(Duration::ZERO);
    let (_, _, agent_err) = agent.wait(Duration::ZERO);
    let context = format!(
        "\n--- watch.py stdout:\n{out}\n--- watch.py stderr:\n{err}\n--- sim-plant stderr:\n{plant_err}\n--- joint-agent stderr:\n{agent_err}"
    );
    assert!(
        status.is_some_and(|s| s.success()),
        "watch.py failed ({status:?}){context}"
    );
    let line = out
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .unwrap_or_else(|| panic!("watch.py printed no JSON{context}"));
    let summary: WatchReport = serde_json::from_str(line)
        .unwrap_or_else(|e| panic!("watch.py's JSON does not read as its report: {e}{context}"));
    eprintln!(
        "watch.py: {} samples on {} keys, plant tick {:?}, agent modes {:?}, alive {:?}",
        summary.samples_total,
        summary.keys.len(),
        summary.plant_tick,
        summary.agent_modes,
        summary.alive_before,
    );
    assert!(summary.ok, "{context}");

    let keys = Keys::default();
    let j1: JointId = "J1".parse().unwrap();
    let encoding = |key: &str| {
        summary
            .keys
            .get(key)
            .map(|k| k.encoding.as_str())
            .unwrap_or_else(|| panic!("{key} not seen{context}"))
    };

    // Keys seen by the subscriber on rehabexos/**, with their encodings.
    for key in [keys.status(j1), keys.plant_status()] {
        assert_eq!(encoding(&key), "application/json", "{key}{context}");
    }
    for key in [keys.sensor(j1), keys.command(j1)] {
        assert_eq!(
            encoding(&key),
            "application/octet-stream;rehabexos-wire-v2",
            "{key}{context}"
        );
    }

    // The plant's JSON status, read as its document.
    let plant_status = &summary.status.plant;
    assert_eq!(plant_status.key, keys.plant_status());
    assert!(plant_status.count >= 1, "{context}");
    assert_eq!(plant_status.encoding, "application/json");
    let plant_last = &plant_status.last;
    assert_eq!(plant_last.scenario, "fig8");
    assert_eq!(plant_last.mode, Pacing::RealTime);
    assert!(
        [
            RunState::WaitingForAgents,
            RunState::Settling,
            RunState::Running,
            RunState::Finished
        ]
        .contains(&plant_last.state),
        "{context}"
    );
    assert_eq!(summary.plant_tick, Some(plant_last.tick));
    assert_eq!(plant_last.joints[0].joint, "J1", "{context}");
    assert!(plant_last.joints[0].tau_s_nm.is_finite(), "{context}");

    // The agent's JSON status, read as its document (every field there: the sequence
    // number, plant time, torque and latched faults among them).
    let agent_status = &summary.status.j1;
    assert_eq!(agent_status.key, keys.status(j1));
    assert!(agent_status.count >= 1, "{context}");
    assert_eq!(agent_status.encoding, "application/json");
    let agent_last = &agent_status.last;
    assert_eq!(agent_last.joint, j1);
    assert_eq!(agent_last.law, "jtf1");
    assert_eq!(agent_last.timing_mode, "realtime");
    // Whatever mode the loop is in on this machine, it is one of the documented ones.
    let mode = agent_last.status.as_str();
    assert!(
        ["idle", "running", "protective-stop", "torque-off"].contains(&mode),
        "agent mode {mode}{context}"
    );
    assert_eq!(
        summary.agent_modes.get("J1").cloned().flatten().as_deref(),
        Some(mode)
    );

    // The info queryables answered JSON.
    let agent_info = &summary.info.j1;
    assert_eq!(agent_info.key, keys.info(j1));
    assert_eq!(agent_info.encoding, "application/json");
    assert_eq!(agent_info.joint, "J1");
    assert_eq!(agent_info.law, "jtf1");
    assert!(
        agent_info.friction_model.is_some(),
        "--friction-model is in the agent's info{context}"
    );
    for k in ["k1", "k2", "k3", "k4"] {
        let g = agent_info.gains.get(k).copied().flatten();
        assert!(
            g.is_some_and(f64::is_finite),
            "gain {k} in {}{context}",
            keys.info(j1)
        );
    }
    let plant_info = &summary.info.plant;
    assert_eq!(plant_info.key, keys.plant_info());
    assert_eq!(plant_info.encoding, "application/json");
    assert_eq!(plant_info.scenario, "fig8");
    assert_eq!(plant_info.joints, ["J1"], "{context}");
    assert_eq!(plant_info.ticks_planned, 8000);

    // The liveliness tokens, listed with liveliness().get("rehabexos/alive/**").
    for token in [keys.alive_agent(j1), keys.alive_plant()] {
        assert!(
            summary.alive_before.contains(&token),
            "{token} not listed: {:?}{context}",
            summary.alive_before
        );
    }
}
