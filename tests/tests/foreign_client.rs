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

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use protocol::{JointId, Keys};
use rehabexos_tests::procs::{Proc, binary, free_port};
use serde_json::Value;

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

fn field<'v>(v: &'v Value, path: &[&str]) -> &'v Value {
    path.iter().fold(v, |v, k| &v[*k])
}

fn str_at<'v>(v: &'v Value, path: &[&str]) -> &'v str {
    field(v, path)
        .as_str()
        .unwrap_or_else(|| panic!("{} is not a string in {v}", path.join(".")))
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
    let summary: Value =
        serde_json::from_str(line).unwrap_or_else(|e| panic!("watch.py's JSON: {e}{context}"));
    eprintln!(
        "watch.py: {} samples on {} keys, plant tick {}, agent modes {}, alive {}",
        summary["samples_total"],
        summary["keys"].as_object().map_or(0, serde_json::Map::len),
        summary["plant_tick"],
        summary["agent_modes"],
        summary["alive_before"],
    );
    assert_eq!(summary["ok"], Value::Bool(true), "{context}");

    let keys = Keys::default();
    let j1: JointId = "J1".parse().unwrap();

    // Keys seen by the subscriber on rehabexos/**, with their encodings.
    for key in [keys.status(j1), keys.plant_status()] {
        assert_eq!(
            str_at(&summary, &["keys", &key, "encoding"]),
            "application/json",
            "{key}{context}"
        );
    }
    for key in [keys.sensor(j1), keys.command(j1)] {
        assert_eq!(
            str_at(&summary, &["keys", &key, "encoding"]),
            "application/octet-stream;rehabexos-wire-v1",
            "{key}{context}"
        );
    }

    // The plant's JSON status, parsed.
    let plant_status = &summary["status"]["plant"];
    assert_eq!(plant_status["key"], Value::from(keys.plant_status()));
    assert!(
        plant_status["count"].as_u64().unwrap_or(0) >= 1,
        "{context}"
    );
    assert_eq!(str_at(plant_status, &["encoding"]), "application/json");
    assert_eq!(str_at(plant_status, &["scenario"]), "fig8");
    assert_eq!(str_at(plant_status, &["mode"]), "realtime");
    assert!(
        ["waiting-for-agents", "running", "finished"].contains(&str_at(plant_status, &["state"])),
        "{context}"
    );
    assert!(plant_status["tick"].is_u64(), "plant tick{context}");
    assert!(plant_status["time_s"].is_number(), "plant time_s{context}");
    assert_eq!(summary["plant_tick"], plant_status["tick"]);
    let plant_joints = plant_status["last"]["joints"].as_array().unwrap();
    assert_eq!(plant_joints[0]["joint"], "J1", "{context}");
    assert!(plant_joints[0]["tau_s_nm"].is_number(), "{context}");

    // The agent's JSON status, parsed.
    let agent_status = &summary["status"]["J1"];
    assert_eq!(agent_status["key"], Value::from(keys.status(j1)));
    assert!(
        agent_status["count"].as_u64().unwrap_or(0) >= 1,
        "{context}"
    );
    assert_eq!(str_at(agent_status, &["encoding"]), "application/json");
    assert_eq!(str_at(agent_status, &["joint"]), "J1");
    assert_eq!(str_at(agent_status, &["law"]), "jtf1");
    assert_eq!(str_at(agent_status, &["timing_mode"]), "realtime");
    // Whatever mode the loop is in on this machine, it is one of the documented ones.
    let mode = str_at(agent_status, &["status"]);
    assert!(
        ["idle", "running", "protective-stop", "torque-off"].contains(&mode),
        "agent mode {mode}{context}"
    );
    assert_eq!(summary["agent_modes"]["J1"], Value::from(mode));
    for f in ["sensor_seq", "plant_time_s", "tau_m_nm", "faults_latched"] {
        assert!(
            !agent_status[f].is_null(),
            "agent status field {f}{context}"
        );
    }

    // The info queryables answered JSON.
    let agent_info = &summary["info"]["J1"];
    assert_eq!(agent_info["key"], Value::from(keys.info(j1)));
    assert_eq!(str_at(agent_info, &["encoding"]), "application/json");
    assert_eq!(str_at(agent_info, &["joint"]), "J1");
    assert_eq!(str_at(agent_info, &["law"]), "jtf1");
    assert!(
        agent_info["friction_model"].is_object(),
        "--friction-model is in the agent's info{context}"
    );
    for k in ["k1", "k2", "k3", "k4"] {
        let g = agent_info["gains"][k].as_f64();
        assert!(
            g.is_some_and(f64::is_finite),
            "gain {k} in {}{context}",
            keys.info(j1)
        );
    }
    let plant_info = &summary["info"]["plant"];
    assert_eq!(plant_info["key"], Value::from(keys.plant_info()));
    assert_eq!(str_at(plant_info, &["encoding"]), "application/json");
    assert_eq!(str_at(plant_info, &["scenario"]), "fig8");
    assert_eq!(plant_info["joints"], serde_json::json!(["J1"]), "{context}");
    assert_eq!(plant_info["ticks_planned"], Value::from(8000u64));

    // The liveliness tokens, listed with liveliness().get("rehabexos/alive/**").
    let alive: Vec<&str> = summary["alive_before"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for token in [keys.alive_agent(j1), keys.alive_plant()] {
        assert!(
            alive.contains(&token.as_str()),
            "{token} not listed: {alive:?}{context}"
        );
    }
}
