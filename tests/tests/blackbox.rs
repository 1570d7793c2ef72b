//! The black box across real processes: `sim-plant run` (fig8, lockstep) and a
//! `joint-agent run` over Zenoh on free loopback ports. Mid-run an operator asks the agent
//! for a dump (`joint-agent dump`); at the end the plant stops, the agent's lockstep
//! sensor timeout latches `StaleSensor` and it dumps on that fault by itself. Both files
//! are read by `joint-agent blackbox show` and replayed by `joint-agent blackbox replay`, which must
//! report record == replay.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use joint_agent::blackbox::replay::ReplayReport;
use joint_agent::blackbox::show::FileSummary;
use protocol::status::agent::{AgentStatus, DumpOutcome};
use protocol::{JointId, SystemConfig};
use rehabexos_tests::procs::{Proc, binary, free_port};
use rehabexos_tests::system::open_member_session;

// What this test reads is typed where it is written: `joint-agent dump`'s answer
// (`protocol::status::agent::DumpOutcome`), the file's header
// (`joint_agent::blackbox::show::FileSummary`) and the replay's report
// (`joint_agent::blackbox::replay::ReplayReport`).

fn rxbb_files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "rxbb"))
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    files
}

/// The replay's report, and its text for the messages.
fn replay(file: &std::path::Path) -> (ReplayReport, String) {
    let out = Command::new(binary("joint-agent"))
        .args(["blackbox", "replay"])
        .arg(file)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "joint-agent blackbox replay {file:?}: {stderr}"
    );
    eprintln!("{}", stderr.trim());
    let text = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    let report = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("the replay's report does not read: {e}\n{text}"));
    (report, text)
}

#[test]
fn an_agent_dumps_on_request_and_on_a_fault_and_its_replay_matches_both_exactly() {
    let dir = std::env::temp_dir().join(format!("rehabexos-blackbox-test-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let port = free_port();
    let hub = format!("tcp/127.0.0.1:{port}");
    let prefix = format!("rxtest{port}");
    let jl = SystemConfig::embedded()
        .unwrap()
        .actuator("ag1")
        .unwrap()
        .jl_kg_m2
        .to_string();

    let mut plant = Command::new(binary("sim-plant"));
    plant
        .args(["run", "--scenario", "fig8", "--timing", "lockstep"])
        .args([
            "--duration",
            "20",
            "--summary",
            "-l",
            &hub,
            "--prefix",
            &prefix,
        ])
        .args(["--lockstep-timeout-ms", "5000"]);
    let plant = Proc::spawn("sim-plant", plant);
    let mut agent = Command::new(binary("joint-agent"));
    agent
        .args(["run", "--joint", "J1", "--timing", "lockstep"])
        .args(["--setpoint", "paper", "--friction-model", "--jl", &jl])
        .args(["-e", &hub, "-l", "tcp/127.0.0.1:0", "--prefix", &prefix])
        // The plant's end is a stale sensor 300 ms later: the fault this test waits for.
        .args([
            "--lockstep-timeout-ms",
            "300",
            "--duration",
            "60",
            "--summary",
        ])
        .args(["--blackbox-s", "2"])
        .arg("--blackbox-dir")
        .arg(&dir);
    let mut agent = Proc::spawn("joint-agent", agent);

    // Ask for a dump while the loop runs, once it has run 1.5 s of plant time, so the
    // 2 s box holds more than 1000 samples. In lockstep a loaded machine runs the plant
    // slower than the wall clock (one run had stepped 372 ticks 2 s after the start).
    {
        use zenoh::Wait;
        let (keys, session) = open_member_session(&hub, &prefix).unwrap();
        let j1: JointId = "J1".parse().unwrap();
        let statuses = session
            .declare_subscriber(keys.status(j1))
            .with(zenoh::handlers::RingChannel::new(4))
            .wait()
            .unwrap();
        let give_up = Instant::now() + Duration::from_secs(90);
        let mut tick = None;
        while tick.is_none_or(|t| t < 1500) {
            assert!(
                Instant::now() < give_up,
                "J1 had not stepped 1500 ticks in 90 s: last status at tick {tick:?}"
            );
            if let Ok(Some(sample)) = statuses.recv_timeout(Duration::from_millis(200)) {
                let text = sample.payload().try_to_string().unwrap().to_string();
                let status: AgentStatus = serde_json::from_str(&text)
                    .unwrap_or_else(|e| panic!("J1's status does not read: {e}\n{text}"));
                tick = Some(status.sensor_tick);
            }
        }
        drop(statuses);
        let _ = session.close().wait();
    }
    let asked = Command::new(binary("joint-agent"))
        .args(["dump", "--joint", "J1", "--timeout-ms", "15000"])
        .args(["-e", &hub, "-l", "tcp/127.0.0.1:0", "--prefix", &prefix])
        .output()
        .unwrap();
    let answer_text = String::from_utf8_lossy(&asked.stdout);
    assert!(
        asked.status.success(),
        "joint-agent dump: {} {}",
        answer_text,
        String::from_utf8_lossy(&asked.stderr)
    );
    eprintln!("dump answer: {}", answer_text.trim());
    let answer = match serde_json::from_str(answer_text.trim()).unwrap() {
        DumpOutcome::Written(written) => written,
        DumpOutcome::Failed(failed) => panic!("the dump failed: {failed:?}"),
    };
    assert_eq!(answer.reason, "request");
    assert_eq!(answer.joint.to_string(), "J1");
    assert!(answer.trigger_faults.is_empty(), "{answer:?}");
    let requested = answer.file;

    let (status, _, plant_err) = plant.wait(Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.success()),
        "sim-plant: {plant_err}"
    );
    // The agent latches StaleSensor 300 ms after the last sample and writes the file.
    let give_up = Instant::now() + Duration::from_secs(20);
    let fault_file = loop {
        if let Some(f) = rxbb_files(&dir)
            .into_iter()
            .find(|f| f.to_string_lossy().ends_with("-fault.rxbb"))
        {
            break f;
        }
        assert!(Instant::now() < give_up, "no fault dump in {dir:?}");
        std::thread::sleep(Duration::from_millis(100));
    };
    agent.kill();
    let (_, _, agent_err) = agent.wait(Duration::from_secs(10));
    eprintln!("agent stderr (black-box lines):");
    for line in agent_err.lines().filter(|l| l.contains("black box")) {
        eprintln!("  {line}");
    }

    // Readable without the code.
    let show = Command::new(binary("joint-agent"))
        .args(["blackbox", "show", "--format", "header"])
        .arg(&fault_file)
        .output()
        .unwrap();
    assert!(show.status.success());
    let header: FileSummary = serde_json::from_slice(&show.stdout).unwrap();
    eprintln!(
        "fault file header: reason {}, faults {:?}, records {}, ticks {:?}..{:?}",
        header.reason, header.trigger_faults, header.records, header.first_tick, header.last_tick
    );
    assert_eq!(header.reason, "fault");
    assert_eq!(header.trigger_faults, ["StaleSensor"]);
    let csv = Command::new(binary("joint-agent"))
        .args(["blackbox", "show", "--format", "csv"])
        .arg(&requested)
        .output()
        .unwrap();
    assert!(csv.status.success());
    let csv = String::from_utf8(csv.stdout).unwrap();
    assert!(csv.starts_with("index,kind,"));
    assert!(
        csv.lines()
            .filter(|l| l.contains(",sensor,1,1,running,"))
            .count()
            > 1000
    );

    // Record == replay, for both.
    for file in [&requested, &fault_file] {
        let (report, text) = replay(file);
        assert!(report.divergence.is_none(), "{text}");
        assert!(report.sensor_samples_replayed > 1000, "{text}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
