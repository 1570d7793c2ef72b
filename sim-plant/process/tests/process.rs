#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real `sim-plant run` binary against a fake agent in the test: a zenoh session that
//! holds J1's liveliness token and answers each sensor sample with a zero-torque command
//! (for its first `answer_ticks` samples), on a free loopback port with its own key
//! prefix. Every wait is bounded and the child is killed on timeout; nothing asserts on
//! timing.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use protocol::status::LinkSecurity;
use protocol::status::plant::{PlantInfo, PlantStatus, RunState, RunSummary, StopReason};
use protocol::{JointId, Keys, MotorCommand, Pacing, SensorSample, SupervisorTick};
use zenoh::Wait;
use zenoh_driver::qos::{declare_publisher, wire_encoding};
use zenoh_driver::{Role, Traffic, ZenohArgs};

const CHILD_TIMEOUT: Duration = Duration::from_secs(120);

fn free_port() -> u16 {
    // Below the ephemeral range: see zenoh_driver::free_loopback_port.
    zenoh_driver::free_loopback_port().unwrap()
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
        Traffic::Control,
        Pacing::Lockstep,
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

/// The summary line (last on stdout) as its typed document, and the line itself for the
/// assertions' messages.
fn summary_of(stdout: &str) -> (RunSummary, String) {
    let line = stdout.lines().last().expect("a summary line on stdout");
    let summary = serde_json::from_str(line)
        .unwrap_or_else(|e| panic!("the summary line does not read as a RunSummary: {e}\n{line}"));
    (summary, line.to_owned())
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
    let info: PlantInfo = serde_json::from_slice(&info.payload().to_bytes()).unwrap();
    assert_eq!(info.scenario, "fig7");
    assert_eq!(info.joints.first().map(String::as_str), Some("J1"));
    assert_eq!(info.mode, Pacing::Lockstep);
    assert_eq!(info.ticks_planned, 200);
    assert_eq!(info.status.links, Some(LinkSecurity::Loopback));
    let first_status = status
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .expect("a status while waiting for the agent");
    let first_status: PlantStatus =
        serde_json::from_slice(&first_status.payload().to_bytes()).unwrap();
    assert_eq!(first_status.state, RunState::WaitingForAgents);

    let agent = fake_agent(&session, &keys, u64::MAX, true);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(ok, "sim-plant failed: {stderr}");
    let (summary, line) = summary_of(&stdout);
    assert_eq!(summary.ticks, 200, "{line}");
    assert_eq!(summary.stop, StopReason::MaxTicks);
    assert_eq!(summary.mode, Pacing::Lockstep);
    let j1 = summary.joints.first().expect("J1's report");
    assert_eq!(j1.joint, "J1");
    assert_eq!(j1.counters.misses, 0, "{line}");
    assert_eq!(j1.counters.late, 0, "{line}");
    assert_eq!(j1.rejected, 0, "{line}");
    assert_eq!(j1.counters.applied, 200, "{line}");
    assert_eq!(summary.loop_latency_us.count, 200);
    assert!(summary.loop_latency_us.p50_us.unwrap() > 0.0);
    assert_eq!(summary.trace_rows, Some(200));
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
    let (summary, line) = summary_of(&stdout);
    assert_eq!(summary.ticks, 60, "{line}");
    let j1 = summary.joints.first().expect("J1's report");
    let misses = j1.counters.misses;
    let applied = j1.counters.applied;
    // At least the 40 silent ticks miss; on a very busy machine an early answer could
    // also miss its 20 ms, so only the invariant is exact: every tick is one or the other.
    assert!(misses >= 40, "{line}");
    assert_eq!(misses + applied, 60, "{line}");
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

/// The fake supervisor: for every J1 sample of a tick `n` with `n % every == 0`, waits
/// `delay` (on its own thread, as a supervisor computing would) and acknowledges it with
/// a `SupervisorTick`; before the first acknowledgement it sends one malformed payload.
/// With `lose_token_at = Some(m)` it undeclares its liveliness token on tick `m`'s sample
/// instead of acknowledging it, and acknowledges nothing from then on.
struct FakeSupervisor {
    subscriber: zenoh::pubsub::Subscriber<()>,
    worker: std::thread::JoinHandle<()>,
    acked: Arc<AtomicU64>,
}

fn fake_supervisor(
    session: &zenoh::Session,
    keys: &Keys,
    every: u64,
    delay: Duration,
    lose_token_at: Option<u64>,
) -> FakeSupervisor {
    let j1: JointId = "J1".parse().unwrap();
    let publisher = session
        .declare_publisher(keys.supervisor_tick())
        .wait()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<u64>();
    let subscriber = session
        .declare_subscriber(keys.sensor(j1))
        .callback(move |sample| {
            let sensor: SensorSample = protocol::decode(&sample.payload().to_bytes()).unwrap();
            if sensor.tick.is_multiple_of(every) {
                // The receiver ends with the test; nothing to do then.
                let _ = tx.send(sensor.tick);
            }
        })
        .wait()
        .unwrap();
    // Declared once subscribed, as the plant expects of a supervisor.
    let token = session
        .liveliness()
        .declare_token(keys.alive_supervisor())
        .wait()
        .unwrap();
    let acked = Arc::new(AtomicU64::new(0));
    let count = Arc::clone(&acked);
    let worker = std::thread::Builder::new()
        .name(String::from("fake-supervisor"))
        .spawn(move || {
            let mut token = Some(token);
            let mut seq = 0;
            publisher.put(vec![0xffu8, 0x00, 0x13]).wait().unwrap();
            // Ends when the subscriber (and with it the sender) is dropped.
            while let Ok(tick) = rx.recv() {
                if lose_token_at.is_some_and(|m| tick >= m) {
                    if let Some(token) = token.take() {
                        token.undeclare().wait().unwrap();
                    }
                    continue;
                }
                std::thread::sleep(delay);
                seq += 1;
                let ack = SupervisorTick {
                    seq,
                    timestamp_ns: 0,
                    tick,
                };
                publisher
                    .put(protocol::encode(&ack).unwrap())
                    .wait()
                    .unwrap();
                count.fetch_add(1, Ordering::Relaxed);
            }
        })
        .unwrap();
    FakeSupervisor {
        subscriber,
        worker,
        acked,
    }
}

impl FakeSupervisor {
    fn stop(self) -> u64 {
        self.subscriber.undeclare().wait().unwrap();
        self.worker.join().unwrap();
        self.acked.load(Ordering::Relaxed)
    }
}

#[test]
fn lockstep_waits_for_the_supervisor_on_every_nth_tick() {
    let port = free_port();
    let prefix = unique("supervised");
    let keys = Keys::new(&prefix).unwrap();
    let child = spawn_plant(
        port,
        &prefix,
        &[
            "--max-ticks",
            "200",
            "--supervisor-every",
            "4",
            "--status-hz",
            "0",
        ],
    );
    let session = member_session(port, &prefix);
    // The agent answers at once; the supervisor 5 ms later. A plant that did not wait
    // for it would step on and count its answers late and its ticks missed.
    let supervisor = fake_supervisor(&session, &keys, 4, Duration::from_millis(5), None);
    let _agent = fake_agent(&session, &keys, u64::MAX, false);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(ok, "sim-plant failed: {stderr}");
    let (summary, line) = summary_of(&stdout);
    assert_eq!(summary.ticks, 200, "{line}");
    assert_eq!(
        summary.joints.first().map(|j| j.counters.misses),
        Some(0),
        "{line}"
    );
    let s = summary.supervisor.expect("the supervisor's report");
    assert_eq!(s.every_ticks, 4, "{line}");
    assert_eq!(s.counters.gated_ticks, 50, "{line}");
    assert_eq!(s.counters.acknowledged, 50, "{line}");
    assert_eq!(s.counters.misses, 0, "{line}");
    assert_eq!(s.counters.late, 0, "{line}");
    assert_eq!(s.counters.malformed, 1, "{line}");
    assert!(s.lost_at_tick.is_none(), "{line}");
    assert!(stderr.contains("undecodable SupervisorTick"), "{stderr}");
    assert_eq!(supervisor.stop(), 50);
    session.close().wait().unwrap();
}

#[test]
fn lockstep_stops_waiting_for_a_supervisor_whose_token_is_gone() {
    let port = free_port();
    let prefix = unique("lost");
    let keys = Keys::new(&prefix).unwrap();
    // A long timeout: were the plant to keep waiting for the lost supervisor, its 39
    // remaining gated ticks would take over three minutes, past the child's timeout.
    let child = spawn_plant(
        port,
        &prefix,
        &[
            "--max-ticks",
            "200",
            "--supervisor-every",
            "4",
            "--lockstep-timeout-ms",
            "5000",
            "--status-hz",
            "0",
        ],
    );
    let session = member_session(port, &prefix);
    let supervisor = fake_supervisor(&session, &keys, 4, Duration::ZERO, Some(44));
    let _agent = fake_agent(&session, &keys, u64::MAX, false);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(ok, "sim-plant failed: {stderr}");
    let (summary, line) = summary_of(&stdout);
    assert_eq!(summary.ticks, 200, "{line}");
    let s = summary.supervisor.expect("the supervisor's report");
    // Ticks 0, 4, .., 40 acknowledged; 44, .., 196 stepped without.
    assert_eq!(s.counters.acknowledged, 11, "{line}");
    assert_eq!(s.counters.misses, 39, "{line}");
    assert!(!s.alive, "{line}");
    assert_eq!(s.lost_at_tick, Some(44), "{line}");
    assert_eq!(stderr.matches("is gone at tick").count(), 1, "{stderr}");
    assert_eq!(supervisor.stop(), 11);
    session.close().wait().unwrap();
}

#[test]
fn without_a_supervisor_the_lockstep_plant_names_its_token_and_exits() {
    let port = free_port();
    let prefix = unique("nosupervisor");
    let keys = Keys::new(&prefix).unwrap();
    let child = spawn_plant(
        port,
        &prefix,
        &["--supervisor-every", "4", "--wait-for-agents-ms", "1500"],
    );
    let session = member_session(port, &prefix);
    let _agent = fake_agent(&session, &keys, u64::MAX, false);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(!ok, "must fail without a supervisor; stdout: {stdout}");
    assert!(stderr.contains(&keys.alive_supervisor()), "{stderr}");
    assert!(
        !stderr.contains("no agent"),
        "the agent was there: {stderr}"
    );
    session.close().wait().unwrap();
}

#[test]
fn real_time_accepts_and_ignores_supervisor_every() {
    let port = free_port();
    let prefix = unique("rtsupervisor");
    let keys = Keys::new(&prefix).unwrap();
    let child = spawn_plant_timed(
        port,
        &prefix,
        "realtime",
        &["--max-ticks", "100", "--supervisor-every", "4"],
    );
    let session = member_session(port, &prefix);
    let _agent = fake_agent(&session, &keys, u64::MAX, false);
    let (ok, stdout, stderr) = wait_child(child);
    assert!(ok, "sim-plant failed: {stderr}");
    let (summary, line) = summary_of(&stdout);
    assert_eq!(summary.ticks, 100, "{line}");
    assert!(summary.supervisor.is_none(), "{line}");
    assert!(stderr.contains("--supervisor-every is ignored"), "{stderr}");
    session.close().wait().unwrap();
}

#[test]
fn real_time_steps_with_the_commands_handled_either_way_and_lockstep_refuses_the_callback() {
    for delivery in ["queued", "in-callback", "auto"] {
        let port = free_port();
        let prefix = unique(&format!("delivery-{delivery}"));
        let keys = Keys::new(&prefix).unwrap();
        let child = spawn_plant_timed(
            port,
            &prefix,
            "realtime",
            &["--max-ticks", "200", "--command-delivery", delivery],
        );
        let session = member_session(port, &prefix);
        let _agent = fake_agent(&session, &keys, u64::MAX, false);
        let (ok, stdout, stderr) = wait_child(child);
        assert!(ok, "{delivery}: sim-plant failed: {stderr}");
        let (summary, line) = summary_of(&stdout);
        assert_eq!(summary.ticks, 200, "{line}");
        // The fake agent answers every sample: the plant took (nearly) all of them.
        let j1 = &summary.joints[0];
        assert!(j1.counters.commands >= 100, "{delivery}: {line}");
        session.close().wait().unwrap();
    }
    let port = free_port();
    let prefix = unique("delivery-lockstep");
    let child = spawn_plant_timed(
        port,
        &prefix,
        "lockstep",
        &["--max-ticks", "10", "--command-delivery", "in-callback"],
    );
    let (ok, _, stderr) = wait_child(child);
    assert!(!ok, "lockstep with in-callback must be refused");
    assert!(
        stderr.contains("--command-delivery in-callback is for real time only"),
        "{stderr}"
    );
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
        println!("{timing}: {}", summary_of(&stdout).1);
        println!("{}", stderr.lines().last().unwrap_or_default());
        session.close().wait().unwrap();
    }
}

/// Off loopback without TLS and the access control the plant refuses to start, naming
/// what is missing; with `--insecure` it starts, warns, and its status says so.
#[test]
fn off_loopback_without_tls_the_plant_refuses_to_start_and_with_insecure_says_so() {
    let port = free_port();
    let prefix = unique("exposed");
    // 0.0.0.0 is every address of the machine, loopback among them.
    let exposed = |extra: &[&str]| {
        let mut command = Command::new(env!("CARGO_BIN_EXE_sim-plant"));
        command
            .args(["run", "--scenario", "fig7", "--timing", "lockstep"])
            .args(["-l", &format!("tcp/0.0.0.0:{port}"), "--prefix", &prefix])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        command.spawn().unwrap()
    };
    let (ok, _, stderr) = wait_child(exposed(&["--wait-for-agents-ms", "300"]));
    assert!(!ok, "started off loopback without TLS: {stderr}");
    let refused = format!("tcp/0.0.0.0:{port} leaves loopback");
    for what in [
        refused.as_str(),
        "is not TLS",
        "access control",
        "--insecure",
    ] {
        assert!(stderr.contains(what), "{what}: {stderr}");
    }

    let child = exposed(&["--wait-for-agents-ms", "30000", "--insecure"]);
    let session = member_session(port, &prefix);
    let keys = Keys::new(&prefix).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let info: PlantInfo = loop {
        let replies = session
            .get(keys.plant_info())
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        if let Ok(Some(reply)) = replies.recv_timeout(Duration::from_millis(600))
            && let Ok(sample) = reply.result()
        {
            break serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
        }
        assert!(
            Instant::now() < deadline,
            "the insecure plant never answered"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(info.status.links, Some(LinkSecurity::Insecure));
    session.close().wait().unwrap();
    let mut child = child;
    child.kill().unwrap();
    let (_, _, stderr) = wait_child(child);
    assert!(
        stderr.contains("warning: --insecure"),
        "no warning on the console: {stderr}"
    );
}
