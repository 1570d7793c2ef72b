//! Records and live views in the ecosystem's formats, end to end, judged by readers
//! nobody here wrote: the Python `mcap` package reads a record of `exo-lab launch`
//! (`tests/python/check_mcap.py`), and a client of the Foxglove WebSocket protocol
//! written against its specification subscribes to the live view
//! (`tests/python/foxglove_ws_client.py`). A record played back onto Zenoh and recorded
//! again gives the same messages.
//!
//! Needs `python3` with `mcap` and `websockets`: `python3 -m pip install mcap websockets`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use rehabexos_tests::launch::LaunchReport;
use rehabexos_tests::procs::{Proc, free_port};
use serde::Deserialize;

const INSTALL: &str = "python3 -m pip install mcap websockets";
const JOINTS: [&str; 4] = ["J1", "J2", "J3", "J4"];

fn exo_lab() -> Command {
    Command::new(env!("CARGO_BIN_EXE_exo-lab"))
}

fn script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join(name)
}

fn temp_dir(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("rehabexos-foxglove-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Fails the test with the install command if python3, `mcap` or `websockets` is missing.
fn require_python() {
    let mut cmd = Command::new("python3");
    cmd.args(["-c", "import mcap, websockets"]);
    let (status, _, err) = Proc::spawn("python3", cmd).wait(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| s.success()),
        "python3 with mcap and websockets is needed; install them with: {INSTALL}\npython3 said: {}",
        err.trim()
    );
}

/// One channel as the Python reader saw it.
#[derive(Debug, Deserialize)]
struct ChannelSeen {
    count: u64,
    schema_name: Option<String>,
    schema_encoding: Option<String>,
    message_encoding: String,
    monotonic: bool,
    decode_errors: u64,
    #[serde(default)]
    samples: Vec<serde_json::Value>,
}

/// `check_mcap.py`'s document.
#[derive(Debug, Deserialize)]
struct McapSeen {
    valid: bool,
    error: Option<String>,
    has_summary: bool,
    channels: BTreeMap<String, ChannelSeen>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    attachments: Vec<String>,
}

fn check_mcap(path: &Path, samples: &[&str]) -> McapSeen {
    let mut cmd = Command::new("python3");
    cmd.arg(script("check_mcap.py")).arg(path);
    for topic in samples {
        cmd.args(["--samples", topic]);
    }
    let (status, out, err) = Proc::spawn("check_mcap.py", cmd).wait(Duration::from_secs(120));
    assert!(status.is_some(), "check_mcap.py did not finish: {err}");
    serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("check_mcap.py printed no document ({e}): {out}\n{err}"))
}

/// `exo-lab launch` of the arm for `duration_s`, with extra arguments; its report.
fn launch(duration_s: &str, extra: &[&str]) -> (LaunchReport, String) {
    let mut cmd = exo_lab();
    cmd.args([
        "launch",
        "arm-hold",
        "--duration",
        duration_s,
        "--json",
        "--every",
        "100",
    ]);
    cmd.args(["--hub-port", &free_port().to_string()]);
    cmd.args(extra);
    let (status, out, err) = Proc::spawn("exo-lab launch", cmd).wait(Duration::from_secs(240));
    assert!(
        status.is_some_and(|s| s.success()),
        "launch failed: {status:?}\n{err}"
    );
    let report: LaunchReport = serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("no launch report ({e}):\n{out}\n{err}"));
    (report, err)
}

#[test]
fn a_launch_record_reads_in_the_reference_reader_with_every_message_counted() {
    require_python();
    let dir = temp_dir("launch");
    let file = dir.join("run.mcap");
    let (report, err) = launch("4", &["--record", file.to_str().unwrap()]);
    let seen = check_mcap(
        &file,
        &["/rehabexos/J1/state", "/robot_description", "/tracking/J1"],
    );
    assert!(seen.valid && seen.has_summary, "{:?}\n{err}", seen.error);

    let plant = report
        .summaries
        .plant
        .as_ref()
        .expect("the plant's summary");
    for j in JOINTS {
        let agent = report.summaries.agents[j]
            .as_ref()
            .expect("the agent's summary");
        for (leaf, kind) in [
            ("sensor", "SensorSample"),
            ("command", "MotorCommand"),
            ("state", "JointState"),
            ("setpoint", "Setpoint"),
        ] {
            let topic = format!("/rehabexos/{j}/{leaf}");
            let c = seen
                .channels
                .get(&topic)
                .unwrap_or_else(|| panic!("{topic} missing: {:?}", seen.channels.keys()));
            assert_eq!(
                c.schema_name.as_deref(),
                Some(format!("rehabexos.{kind}").as_str()),
                "{topic}"
            );
            assert_eq!(c.schema_encoding.as_deref(), Some("jsonschema"), "{topic}");
            assert_eq!(c.message_encoding, "json", "{topic}");
            assert_eq!(c.decode_errors, 0, "{topic}");
        }
        // The counts the processes keep themselves: a sample per joint per tick, and the
        // commands and states each agent's driver put.
        let count = |leaf: &str| seen.channels[&format!("/rehabexos/{j}/{leaf}")].count;
        let record_lines: Vec<&str> = err.lines().filter(|l| l.contains("[record]")).collect();
        let record_lines = record_lines.join("\n");
        assert_eq!(
            count("sensor"),
            plant.ticks,
            "{j} sensor samples against the plant's ticks\n{record_lines}"
        );
        assert_eq!(
            count("command"),
            agent.shell.commands_put,
            "{j} commands against the agent's puts\n{record_lines}"
        );
        assert_eq!(
            count("state"),
            agent.shell.states_put,
            "{j} states against the agent's puts\n{record_lines}"
        );
        let tracking = &seen.channels[&format!("/tracking/{j}")];
        assert_eq!(
            tracking.count,
            count("state"),
            "{j}: a tracking message per state"
        );
        assert_eq!(tracking.schema_name.as_deref(), Some("rehabexos.Tracking"));
        assert!(
            agent.shell.states_put > 100,
            "{j}: {} states",
            agent.shell.states_put
        );
        assert!(
            seen.channels
                .contains_key(&format!("/rehabexos/plant/truth/{j}")),
            "{j} truth"
        );
        assert!(
            seen.channels
                .contains_key(&format!("/rehabexos/{j}/status")),
            "{j} status"
        );
    }
    for (topic, c) in &seen.channels {
        assert!(c.monotonic, "{topic}: log times go backwards");
    }
    let tf = &seen.channels["/tf"];
    assert_eq!(tf.schema_name.as_deref(), Some("foxglove.FrameTransforms"));
    assert!(tf.count > 50, "{} transforms in 4 s", tf.count);
    let urdf = &seen.channels["/robot_description"];
    assert_eq!(urdf.schema_name.as_deref(), Some("std_msgs/String"));
    assert!(
        urdf.samples[0]["data"].as_str().unwrap().contains("<robot"),
        "{:?}",
        urdf.samples[0]
    );
    assert_eq!(
        seen.channels["/events"].schema_name.as_deref(),
        Some("foxglove.Log")
    );
    assert_eq!(
        seen.channels["/rehabexos/supervisor/status"].message_encoding,
        "json"
    );
    let state = &seen.channels["/rehabexos/J1/state"].samples[0];
    assert_eq!(state["joint"], "J1", "{state}");
    assert!(state["tau_s_nm"].is_number(), "{state}");
    assert_eq!(seen.metadata["rehabexos"]["prefix"], "rehabexos");
    assert_eq!(seen.metadata["launch"]["scenario"], "arm-hold");
    assert_eq!(seen.metadata["launch"]["seed"], "1");
    assert_eq!(
        seen.metadata["plant"]["scenario"], "arm-hold",
        "{:?}",
        seen.metadata
    );
    assert_eq!(seen.metadata["plant"]["seed"], "1");
    assert!(seen.metadata["versions"].contains_key("wire_format"));
    assert!(
        seen.attachments.iter().any(|a| a.ends_with(".urdf")),
        "{:?}",
        seen.attachments
    );
    assert!(
        seen.attachments.iter().any(|a| a.ends_with(".toml")),
        "{:?}",
        seen.attachments
    );

    // The saved layout shows what the record holds: every topic it plots or lists is a
    // channel, and every field it plots of a sampled channel is in its messages.
    let layout: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/foxglove/rehabexos-layout.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let mut shown = Vec::new();
    for (panel, config) in layout["configById"].as_object().unwrap() {
        for path in config["paths"].as_array().into_iter().flatten() {
            shown.push((panel.clone(), path["value"].as_str().unwrap().to_owned()));
        }
        for key in ["topic", "topicToRender"] {
            if let Some(t) = config.get(key).and_then(serde_json::Value::as_str) {
                shown.push((panel.clone(), t.to_owned()));
            }
        }
        for layer in config
            .get("layers")
            .and_then(|l| l.as_object())
            .into_iter()
            .flatten()
        {
            if let Some(t) = layer.1.get("topic").and_then(serde_json::Value::as_str) {
                shown.push((panel.clone(), t.to_owned()));
            }
        }
    }
    assert!(shown.len() > 20, "{shown:?}");
    for (panel, path) in &shown {
        let (topic, field) = path
            .split_once('.')
            .map_or((path.as_str(), None), |(t, f)| (t, Some(f)));
        let channel = seen
            .channels
            .get(topic)
            .unwrap_or_else(|| panic!("{panel}: {topic} is not recorded"));
        // The tracking messages have a fixed shape; status documents fill in as the
        // system starts, so only their topics are checked.
        if let (Some(field), Some(sample), true) = (
            field,
            channel.samples.first(),
            topic.starts_with("/tracking/"),
        ) {
            let value = field.split('.').fold(sample, |v, part| &v[part]);
            assert!(!value.is_null(), "{panel}: {path} is not in {sample}");
        }
    }

    // The CSV export of the same file: a row per state report.
    let csv = dir.join("csv");
    let (status, _, err) = Proc::spawn("exo-lab export", {
        let mut c = exo_lab();
        c.arg("export").arg(&file).arg("--csv").arg(&csv);
        c.arg("--plot").arg(dir.join("plots"));
        c
    })
    .wait(Duration::from_secs(60));
    assert!(status.is_some_and(|s| s.success()), "{err}");
    for j in JOINTS {
        let png = std::fs::read(dir.join("plots").join(format!("{j}.png"))).unwrap();
        assert!(
            png.starts_with(b"\x89PNG") && png.len() > 10_000,
            "{j}.png: {} bytes",
            png.len()
        );
    }
    let states = std::fs::read_to_string(csv.join("states.csv")).unwrap();
    let rows = states.lines().count() as u64 - 1;
    let expected: u64 = JOINTS
        .iter()
        .map(|j| seen.channels[&format!("/rehabexos/{j}/state")].count)
        .sum();
    assert_eq!(rows, expected);
    assert!(states.starts_with("joint,sensor_tick,theta_l_rad,tau_s_nm,"));

    // A URDF that does not read is named before anything is recorded.
    let mut bad = exo_lab();
    bad.arg("record").arg("--out").arg(dir.join("never.mcap"));
    bad.arg("--urdf").arg(csv.join("states.csv"));
    let (status, _, bad_err) =
        Proc::spawn("exo-lab record --urdf", bad).wait(Duration::from_secs(60));
    assert!(status.is_some_and(|s| !s.success()), "{bad_err}");
    assert!(
        bad_err.contains("the URDF") && bad_err.contains("states.csv"),
        "{bad_err}"
    );
    assert!(!dir.join("never.mcap").exists());

    // A file cut short, and a file that is not MCAP, are refused by name.
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    for (path, says) in [
        (&cut, "damaged or cut short"),
        (&dir.join("csv/states.csv"), "is not an MCAP file"),
    ] {
        for verb in ["export", "play"] {
            let mut c = exo_lab();
            c.arg(verb).arg(path);
            if verb == "export" {
                c.arg("--csv").arg(dir.join("never"));
            }
            let (status, _, err) = Proc::spawn("exo-lab", c).wait(Duration::from_secs(60));
            assert!(
                status.is_some_and(|s| !s.success()),
                "{verb} {path:?} succeeded"
            );
            assert!(err.contains(says), "{verb} {path:?}: {err}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// One topic as the WebSocket client saw it.
#[derive(Debug, Deserialize)]
struct TopicSeen {
    count: u64,
    /// By the frames' timestamps: what the view served.
    rate_hz: f64,
    /// By the client's arrival times: what the client kept up with.
    arrival_rate_hz: f64,
    first: Option<serde_json::Value>,
    schema_name: Option<String>,
    /// Frames whose payload's `seq` does not follow the previous frame's.
    seq_breaks: u64,
    /// The last `seq` minus the first.
    seq_span: u64,
}

/// `foxglove_ws_client.py`'s document.
#[derive(Debug, Deserialize)]
struct ViewSeen {
    subprotocol: Option<String>,
    advertised: Vec<String>,
    missing: Vec<String>,
    topics: BTreeMap<String, TopicSeen>,
    error: Option<String>,
}

#[test]
fn the_live_view_serves_the_joint_signals_and_a_recorder_stopped_by_ctrl_c_leaves_a_valid_file() {
    require_python();
    let dir = temp_dir("view");
    let view_port = free_port();
    let hub_port = free_port();
    let mut cmd = exo_lab();
    cmd.args(["launch", "arm-hold", "--duration", "12", "--every", "100"]);
    cmd.args(["--hub-port", &hub_port.to_string()]);
    cmd.args(["--view", &format!("127.0.0.1:{view_port}")]);
    let system = Proc::spawn("exo-lab launch --view", cmd);

    // A recorder joining the running system from outside, stopped by Ctrl-C.
    let file = dir.join("interrupted.mcap");
    let mut rec = exo_lab();
    rec.args([
        "record",
        "--out",
        file.to_str().unwrap(),
        "-e",
        &format!("tcp/127.0.0.1:{hub_port}"),
    ]);
    let recorder = Proc::spawn("exo-lab record", rec);

    let topics = [
        "/rehabexos/J1/sensor",
        "/rehabexos/J4/state",
        "/tf",
        "/robot_description",
        "/events",
    ];
    let mut client = Command::new("python3");
    client.arg(script("foxglove_ws_client.py"));
    client.args([
        "--url",
        &format!("ws://127.0.0.1:{view_port}"),
        "--seconds",
        "3",
    ]);
    for t in topics {
        client.args(["--topic", t]);
    }
    // The client retries for 10 s while the launcher builds and starts the processes.
    let (status, out, err) =
        Proc::spawn("foxglove_ws_client.py", client).wait(Duration::from_secs(60));
    std::thread::sleep(Duration::from_secs(1));
    let _ = Command::new("kill")
        .args(["-INT", &recorder.id().unwrap().to_string()])
        .status();
    let (rec_status, _, rec_err) = recorder.wait(Duration::from_secs(30));
    let (sys_status, _, sys_err) = system.wait(Duration::from_secs(240));
    assert!(
        sys_status.is_some_and(|s| s.success()),
        "launch --view failed:\n{sys_err}"
    );

    let seen: ViewSeen = serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("no client document ({e}): {out}\n{err}"));
    assert!(
        status.is_some_and(|s| s.success()),
        "{:?}: {out}\n{err}\n{sys_err}",
        seen.error
    );
    assert!(
        seen.subprotocol
            .as_deref()
            .is_some_and(|p| p.starts_with("foxglove.")),
        "{:?}",
        seen.subprotocol
    );
    assert!(
        seen.missing.is_empty(),
        "not advertised: {:?} of {:?}",
        seen.missing,
        seen.advertised
    );
    let sensor = &seen.topics["/rehabexos/J1/sensor"];
    eprintln!(
        "J1 sensor: served at {} Hz, read at {} Hz ({} samples, {} sequence breaks)",
        sensor.rate_hz, sensor.arrival_rate_hz, sensor.count, sensor.seq_breaks
    );
    // The view serves every sample the plant sent while the client read, in order: a
    // gap would be a sample lost in the bridge or its server. How fast the plant ran is
    // not this test's: on a loaded machine it falls behind the wall clock for seconds
    // (and catches up later), so the rate is only bounded by the plant's 1 kHz.
    // On failure, everything the client saw and what the launch's processes said.
    assert!(
        sensor.count > 300,
        "J1: only {} samples in 3 s of the live view\nclient: {out}\n{err}\nlaunch:\n{sys_err}",
        sensor.count
    );
    assert_eq!(
        (sensor.seq_breaks, sensor.seq_span),
        (0, sensor.count - 1),
        "J1 samples lost or out of order in the live view ({} served at {} Hz)",
        sensor.count,
        sensor.rate_hz
    );
    assert!(
        sensor.rate_hz < 1500.0,
        "J1 sensor served at {} Hz, above the plant's 1 kHz",
        sensor.rate_hz
    );
    assert_eq!(
        sensor.schema_name.as_deref(),
        Some("rehabexos.SensorSample")
    );
    assert_eq!(sensor.first.as_ref().unwrap()["joint"], "J1");
    assert!(seen.topics["/rehabexos/J4/state"].count > 100);
    assert!(
        seen.topics["/tf"].count > 20,
        "{} transforms",
        seen.topics["/tf"].count
    );
    assert!(seen.topics["/robot_description"].count >= 1);

    assert!(
        rec_status.is_some_and(|s| s.success()),
        "the recorder at Ctrl-C: {rec_status:?}\n{rec_err}"
    );
    let record = check_mcap(&file, &[]);
    assert!(
        record.valid && record.has_summary,
        "{:?}\n{rec_err}",
        record.error
    );
    assert!(
        record.channels["/rehabexos/J1/sensor"].count > 500,
        "{rec_err}"
    );
    // Joined from outside, it asked the plant for its scenario and seed.
    assert_eq!(
        record.metadata["plant"]["scenario"], "arm-hold",
        "{:?}",
        record.metadata
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn record_then_play_then_record_gives_the_same_messages() {
    require_python();
    let dir = temp_dir("replay");
    let first = dir.join("first.mcap");
    launch("2", &["--record", first.to_str().unwrap()]);

    // The second recorder listens; the player joins it as a client, under another prefix.
    let port = free_port();
    let second = dir.join("second.mcap");
    let mut rec = exo_lab();
    rec.args([
        "record",
        "--out",
        second.to_str().unwrap(),
        "--idle",
        "3",
        "--prefix",
        "replayed",
    ]);
    rec.args(["-l", &format!("tcp/127.0.0.1:{port}")]);
    let recorder = Proc::spawn("exo-lab record", rec);
    // Its session listens before it subscribes; then a moment for the subscription.
    let give_up = std::time::Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            std::time::Instant::now() < give_up,
            "the recorder never listened"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    let mut play = exo_lab();
    play.arg("play")
        .arg(&first)
        .args(["--prefix", "replayed", "--json"]);
    play.args(["-e", &format!("tcp/127.0.0.1:{port}")]);
    let (status, out, err) = Proc::spawn("exo-lab play", play).wait(Duration::from_secs(120));
    assert!(status.is_some_and(|s| s.success()), "{err}");
    let played: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(played["put_errors"], 0, "{played}");
    assert_eq!(played["keys_unmatched"], 0, "{played}");
    let (rec_status, _, rec_err) = recorder.wait(Duration::from_secs(60));
    assert!(rec_status.is_some_and(|s| s.success()), "{rec_err}");
    assert!(rec_err.contains("the system was lost"), "{rec_err}");

    let read = |path: &Path, prefix: &str| {
        let record = foxglove_bridge::file::RecordFile::read(path).unwrap();
        let mut by_key: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
        for m in record.messages {
            if let Some(key) = m.key {
                let rest = key.strip_prefix(prefix).unwrap().to_owned();
                by_key.entry(rest).or_default().push(m.data);
            }
        }
        by_key
    };
    let a = read(&first, "rehabexos");
    let b = read(&second, "replayed");
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (key, messages) in &a {
        assert_eq!(messages.len(), b[key].len(), "{key}: message counts");
        assert!(messages == &b[key], "{key}: the messages differ");
    }
    assert_eq!(
        played["put"].as_u64().unwrap(),
        a.values().map(|v| v.len() as u64).sum::<u64>()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn play_refuses_to_command_a_live_system() {
    use foxglove_bridge::file::{RecordFile, Recorded, Replay};
    use foxglove_bridge::play::{PlayError, play};
    let hub_port = free_port();
    let mut cmd = exo_lab();
    cmd.args(["launch", "arm-hold", "--duration", "10", "--every", "100"]);
    cmd.args(["--hub-port", &hub_port.to_string()]);
    let live = Proc::spawn("exo-lab launch", cmd);
    // A record of one harmless document, played again and again until the system is up.
    let record = RecordFile {
        messages: vec![Recorded {
            topic: "/rehabexos/J1/status".to_owned(),
            key: Some("rehabexos/J1/status".to_owned()),
            replay: Replay::Json,
            schema_name: None,
            log_time_ns: 1,
            data: b"{}".to_vec(),
        }],
        metadata: BTreeMap::new(),
    };
    let zenoh = zenoh_driver::session::ZenohArgs {
        connect: vec![format!("tcp/127.0.0.1:{hub_port}")],
        ..zenoh_driver::session::ZenohArgs::default()
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let give_up = std::time::Instant::now() + Duration::from_secs(120);
    let refused = loop {
        match play(&record, &zenoh, 1.0, &stop) {
            Err(e @ PlayError::SystemAlive { .. }) => break e,
            // Once it reaches the hub, it must refuse: a play that went out is a failure.
            Ok(report) => panic!("played onto the system: {report:?}"),
            other if std::time::Instant::now() > give_up => panic!("never refused: {other:?}"),
            _ => std::thread::sleep(Duration::from_millis(300)),
        }
    };
    let (status, _, err) = live.wait(Duration::from_secs(240));
    assert!(status.is_some_and(|s| s.success()), "{err}");
    let text = refused.to_string();
    // It names what it saw alive: whichever of the system's processes it heard of first
    // (under load the supervisor's token has come before the plant's).
    let PlayError::SystemAlive { prefix, alive } = refused else {
        unreachable!("the loop breaks on SystemAlive only")
    };
    assert_eq!(prefix, "rehabexos", "{text}");
    let processes = ["plant", "supervisor", "J1", "J2", "J3", "J4"];
    assert!(
        !alive.is_empty() && alive.split(", ").all(|name| processes.contains(&name)),
        "{text}"
    );
    assert!(
        text.contains("a system is alive under \"rehabexos\""),
        "{text}"
    );
}
