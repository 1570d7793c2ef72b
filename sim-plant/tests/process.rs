#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real `sim-plant run` binary against a fake agent in the test: a zenoh session that
//! holds J1's liveliness token and answers each sensor sample with a zero-torque command
//! (for its first `answer_ticks` samples), on a free loopback port with its own key
//! prefix. Every wait is bounded and the child is killed on timeout; nothing asserts on
//! timing.

use std::io::Read;
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use protocol::qos::{declare_publisher, wire_encoding};
use protocol::{
    JointId, Keys, MotorCommand, Pacing, Role, SensorSample, Traffic, ZenohArgs, publisher_qos,
};
use zenoh::Wait;

const CHILD_TIMEOUT: Duration = Duration::from_secs(120);

fn free_port() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().port()
}

fn unique(name: &str) -> String {
    format!("simplanttest{}x{name}", std::process::id())
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("{}.csv", unique(name)))
}

/// A session in the default member role, connected to the plant's endpoint.
fn member_session(port: u16, prefix: &str) -> zenoh::Session {
    let args = ZenohArgs {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        prefix: prefix.to_owned(),
        ..ZenohArgs::default()
    };
    args.open(Role::Member).unwrap()
}

fn spawn_plant(port: u16, prefix: &str, extra: &[&str]) -> Child {
    spawn_plant_timed(port, prefix, "lockstep", extra)
}

fn spawn_plant_timed(port: u16, prefix: &str, timing: &str, extra: &[&str]) -> Child {
    plant_command(
        Command::new(env!("CARGO_BIN_EXE_sim-plant")),
        port,
        prefix,
        timing,
        extra,
    )
    .spawn()
    .unwrap()
}

fn plant_command(
    mut command: Command,
    port: u16,
    prefix: &str,
    timing: &str,
    extra: &[&str],
) -> Command {
    command
        .args(["run", "--scenario", "fig7", "--timing", timing, "--summary"])
        .args(["-l", &format!("tcp/127.0.0.1:{port}"), "--prefix", prefix])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    command
}

/// Waits for the child with a bound; kills it on timeout. Returns (success, stdout, stderr).
fn wait_child(mut child: Child) -> (bool, String, String) {
    let deadline = Instant::now() + CHILD_TIMEOUT;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            child.kill().ok();
            child.wait().ok();
            panic!("sim-plant did not finish within {CHILD_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stdout = String::new();
    let mut stderr = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    (status.success(), stdout, stderr)
}

/// The fake agent: answers the first `answer_ticks` samples of J1 with 0 Nm. With
/// `token_first` it declares its token, waits, then subscribes (as joint-agent does): the
/// plant must then wait for the subscriber too, or tick 0's sample is lost.
struct FakeAgent {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
    answered: Arc<AtomicU64>,
}

fn fake_agent(
    session: &zenoh::Session,
    keys: &Keys,
    answer_ticks: u64,
    token_first: bool,
) -> FakeAgent {
    let j1: JointId = "J1".parse().unwrap();
    let declare_token = || {
        session
            .liveliness()
            .declare_token(keys.alive_agent(j1))
            .wait()
            .unwrap()
    };
    let early_token = token_first.then(|| {
        let token = declare_token();
        std::thread::sleep(Duration::from_millis(300));
        token
    });
    let publisher = declare_publisher(
        session,
        keys.command(j1),
        publisher_qos(Traffic::Control, Pacing::Lockstep),
        wire_encoding(),
    )
    .unwrap();
    let answered = Arc::new(AtomicU64::new(0));
    let count = Arc::clone(&answered);
    let subscriber = session
        .declare_subscriber(keys.sensor(j1))
        .callback(move |sample| {
            let sensor: SensorSample = protocol::decode(&sample.payload().to_bytes()).unwrap();
            if sensor.tick >= answer_ticks {
                return;
            }
            let command = MotorCommand {
                joint: j1,
                seq: sensor.seq,
                timestamp_ns: 0,
                tau_m_nm: 0.0,
                sensor_seq: sensor.seq,
                sensor_tick: sensor.tick,
                sensor_timestamp_ns: sensor.timestamp_ns,
            };
            publisher
                .put(protocol::encode(&command).unwrap())
                .wait()
                .unwrap();
            count.fetch_add(1, Ordering::Relaxed);
        })
        .wait()
        .unwrap();
    let token = early_token.unwrap_or_else(declare_token);
    FakeAgent {
        _subscriber: subscriber,
        _token: token,
        answered,
    }
}

fn summary_of(stdout: &str) -> serde_json::Value {
    let line = stdout.lines().last().expect("a summary line on stdout");
    serde_json::from_str(line).unwrap()
}

#[test]
fn lockstep_with_an_agent_steps_every_tick_without_a_miss() {
    let port = free_port();
    let prefix = unique("full");
    let keys = Keys::new(&prefix).unwrap();
    let trace = temp_path("full");
    let trace_arg = trace.to_str().unwrap().to_owned();
    let child = spawn_plant(
        port,
        &prefix,
        &["--max-ticks", "200", "--trace-csv", &trace_arg],
    );
    let session = member_session(port, &prefix);

    // While the plant waits for its agent, it publishes its status and answers its info
    // query: what a person with zenoh's tools would see.
    let status = session
        .declare_subscriber(keys.plant_status())
        .wait()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let info = loop {
        let replies = session
            .get(keys.plant_info())
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        if let Ok(Some(reply)) = replies.recv_timeout(Duration::from_millis(600))
            && let Ok(sample) = reply.result()
        {
            break sample.clone();
        }
        assert!(
            Instant::now() < deadline,
            "the plant never answered its info query"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(info.key_expr().as_str(), keys.plant_info());
    assert_eq!(info.encoding(), &zenoh::bytes::Encoding::APPLICATION_JSON);
    let info: serde_json::Value = serde_json::from_slice(&info.payload().to_bytes()).unwrap();
    assert_eq!(info["scenario"], "fig7");
    assert_eq!(info["joints"][0], "J1");
    assert_eq!(info["mode"], "lockstep");
    assert_eq!(info["ticks_planned"], 200);
    let first_status = status
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .expect("a status while waiting for the agent");
    let first_status: serde_json::Value =
        serde_json::from_slice(&first_status.payload().to_bytes()).unwrap();
    assert_eq!(first_status["state"], "waiting-for-agents");

    let agent = fake_agent(&session, &keys, u64::MAX, true);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(ok, "sim-plant failed: {stderr}");
    let summary = summary_of(&stdout);
    assert_eq!(summary["ticks"], 200, "{summary}");
    assert_eq!(summary["stop"], "max-ticks");
    assert_eq!(summary["mode"], "lockstep");
    let j1 = &summary["joints"][0];
    assert_eq!(j1["joint"], "J1");
    assert_eq!(j1["misses"], 0, "{summary}");
    assert_eq!(j1["late"], 0, "{summary}");
    assert_eq!(j1["rejected"], 0, "{summary}");
    assert_eq!(j1["applied"], 200, "{summary}");
    assert_eq!(summary["loop_latency_us"]["count"], 200);
    assert!(summary["loop_latency_us"]["p50_us"].as_f64().unwrap() > 0.0);
    assert_eq!(summary["trace_rows"], 200);
    assert_eq!(agent.answered.load(Ordering::Relaxed), 200);

    let text = std::fs::read_to_string(&trace).unwrap();
    std::fs::remove_file(&trace).ok();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(sim_plant::TRACE_CSV_HEADER));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 200);
    for (tick, row) in rows.iter().enumerate() {
        let fields: Vec<&str> = row.split(',').collect();
        assert_eq!(fields.len(), 12);
        assert_eq!(fields[1], tick.to_string());
        assert_eq!(fields[2], "J1");
        assert_eq!(fields[7], "0", "the agent commanded 0 Nm");
    }
    session.close().wait().unwrap();
}

#[test]
fn lockstep_counts_misses_when_the_agent_goes_silent_and_still_ends() {
    let port = free_port();
    let prefix = unique("silent");
    let keys = Keys::new(&prefix).unwrap();
    let child = spawn_plant(
        port,
        &prefix,
        &[
            "--max-ticks",
            "60",
            "--lockstep-timeout-ms",
            "20",
            "--status-hz",
            "0",
        ],
    );
    let session = member_session(port, &prefix);
    // Answers ticks 0..20, then keeps its token but never answers again.
    let _agent = fake_agent(&session, &keys, 20, false);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(ok, "sim-plant failed: {stderr}");
    let summary = summary_of(&stdout);
    assert_eq!(summary["ticks"], 60, "{summary}");
    let j1 = &summary["joints"][0];
    let misses = j1["misses"].as_u64().unwrap();
    let applied = j1["applied"].as_u64().unwrap();
    // At least the 40 silent ticks miss; on a very busy machine an early answer could
    // also miss its 20 ms, so only the invariant is exact: every tick is one or the other.
    assert!(misses >= 40, "{summary}");
    assert_eq!(misses + applied, 60, "{summary}");
    session.close().wait().unwrap();
}

#[test]
fn without_an_agent_the_plant_names_the_missing_joint_and_exits() {
    let port = free_port();
    let prefix = unique("none");
    let child = spawn_plant(port, &prefix, &["--wait-for-agents-ms", "300"]);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(!ok, "must fail without an agent; stdout: {stdout}");
    assert!(stderr.contains("J1"), "{stderr}");
    assert!(stderr.contains(&format!("{prefix}/alive/J1")), "{stderr}");
}

/// Not a check: prints the figures of a longer lockstep and real-time run with the fake
/// agent (`cargo test -p sim-plant --test process -- --ignored --nocapture`).
#[test]
#[ignore = "measurement, prints figures"]
fn measure_lockstep_rate_and_real_time_pacing() {
    let spin = std::env::var("SIM_PLANT_SPIN_MAX_US").unwrap_or_else(|_| String::from("200"));
    for (timing, ticks) in [("lockstep", "10000"), ("realtime", "10000")] {
        let port = free_port();
        let prefix = unique(timing);
        let keys = Keys::new(&prefix).unwrap();
        // With GNU time where there is one, for the plant's CPU use.
        let time = std::path::Path::new("/usr/bin/time");
        let command = if time.exists() {
            let mut c = Command::new(time);
            c.args(["-f", "plant cpu: user %U s, sys %S s, wall %e s"])
                .arg(env!("CARGO_BIN_EXE_sim-plant"));
            c
        } else {
            Command::new(env!("CARGO_BIN_EXE_sim-plant"))
        };
        let child = plant_command(
            command,
            port,
            &prefix,
            timing,
            &["--max-ticks", ticks, "--spin-max-us", &spin],
        )
        .spawn()
        .unwrap();
        let session = member_session(port, &prefix);
        let _agent = fake_agent(&session, &keys, u64::MAX, false);
        let (ok, stdout, stderr) = wait_child(child);
        assert!(ok, "sim-plant failed: {stderr}");
        println!("{timing}: {}", summary_of(&stdout));
        println!("{}", stderr.lines().last().unwrap_or_default());
        session.close().wait().unwrap();
    }
}
