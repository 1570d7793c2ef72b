//! `joint-agent run` as a process on a loopback Zenoh session: a test session plays the
//! plant (hub), sends sensor samples and gets motor commands back for the same ticks,
//! sees the agent's liveliness token and state reports, and asks its `.info` queryable.
//! Every wait is bounded; the process is killed if it does not stop on its own.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Read;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use joint_agent::design::PaperGains;
use protocol::latency::LatencySummary;
use protocol::status::agent::{AgentInfo, AgentSummary};
use protocol::{JointId, JointState, Keys, MotorCommand, SensorSample, decode, encode};
use serde::Deserialize;
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh_driver::{Role, ZenohArgs};

/// Generous: a loaded 2-core CI machine may take seconds to start a debug binary.
const WAIT: Duration = Duration::from_secs(30);

/// The gains of the info's `gains_in_force` this test reads (the field is a JSON value
/// in `AgentInfo`: its shape is the design code's).
#[derive(Deserialize)]
struct GainsInForce {
    paper: PaperGains,
}

/// The summary line, typed, and its text for the messages.
fn summary_of(stdout: &str) -> (AgentSummary, String) {
    let text = stdout.trim().to_owned();
    let summary = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("the summary line does not read: {e}\n{text}"));
    (summary, text)
}

fn free_port() -> u16 {
    // Below the ephemeral range: see zenoh_driver::free_loopback_port.
    zenoh_driver::free_loopback_port().unwrap()
}

/// Kills the child when the test ends early (a failed assertion).
struct Reaper(Option<Child>);

impl Drop for Reaper {
    fn drop(&mut self) {
        if let Some(child) = &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// What an exited child wrote: stdout, stderr.
fn outputs(child: &mut Child) -> (String, String) {
    let mut stdout = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    (stdout, stderr)
}

fn sample(joint: JointId, tick: u64) -> SensorSample {
    SensorSample {
        joint,
        seq: tick + 1,
        timestamp_ns: tick * 1_000_000,
        tick,
        tau_s_nm: 0.5,
        theta_m_rad: 0.0,
        theta_m_dot_rad_per_s: 0.0,
        theta_l_rad: 0.2,
    }
}

#[test]
fn agent_answers_samples_announces_itself_and_answers_queries() {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let hub_args = ZenohArgs {
        listen: vec![endpoint.clone()],
        ..ZenohArgs::default()
    };
    let session = hub_args.open(Role::Hub).unwrap();
    let keys = Keys::default();
    let j1: JointId = "J1".parse().unwrap();
    let commands = session
        .declare_subscriber(keys.command(j1))
        .with(FifoChannel::new(1024))
        .wait()
        .unwrap();
    let states = session
        .declare_subscriber(keys.state(j1))
        .with(FifoChannel::new(1024))
        .wait()
        .unwrap();
    let sensor = session.declare_publisher(keys.sensor(j1)).wait().unwrap();

    let max_samples = 40u64;
    let child = Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .args(["run", "--joint", "J1", "--timing", "lockstep"])
        .args(["--setpoint", "const:5", "--summary"])
        .args(["--max-samples", &max_samples.to_string()])
        .args(["-e", &endpoint])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut agent = Reaper(Some(child));

    // The liveliness token shows the agent is up.
    let deadline = Instant::now() + WAIT;
    loop {
        let replies = session
            .liveliness()
            .get(keys.alive_all())
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        let alive: Vec<String> =
            std::iter::from_fn(|| replies.recv_timeout(Duration::from_secs(2)).ok().flatten())
                .filter_map(|r| r.result().ok().map(|s| s.key_expr().to_string()))
                .collect();
        if alive.contains(&keys.alive_agent(j1)) {
            break;
        }
        if let Some(status) = agent.0.as_mut().unwrap().try_wait().unwrap() {
            panic!("agent exited early: {status}");
        }
        assert!(
            Instant::now() < deadline,
            "no liveliness token; saw {alive:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // Samples published before the agent's subscription has reached us are lost: repeat
    // fresh ticks until one is answered, then every tick must be answered in order.
    let wait_for_tick = |tick: u64, within: Duration| -> Option<MotorCommand> {
        let until = Instant::now() + within;
        while Instant::now() < until {
            if let Ok(Some(s)) = commands.recv_timeout(Duration::from_millis(50)) {
                let cmd: MotorCommand = decode(&s.payload().to_bytes()).unwrap();
                if cmd.sensor_tick == tick {
                    return Some(cmd);
                }
            }
        }
        None
    };
    let mut tick = 0u64;
    let deadline = Instant::now() + WAIT;
    let first = loop {
        sensor
            .put(encode(&sample(j1, tick)).unwrap())
            .wait()
            .unwrap();
        if let Some(cmd) = wait_for_tick(tick, Duration::from_millis(300)) {
            break cmd;
        }
        assert!(Instant::now() < deadline, "no motor command came back");
        tick += 1;
    };
    assert_eq!(first.joint, j1);
    assert_eq!(first.sensor_seq, tick + 1);
    for _ in 0..10 {
        tick += 1;
        sensor
            .put(encode(&sample(j1, tick)).unwrap())
            .wait()
            .unwrap();
        let cmd = wait_for_tick(tick, WAIT).expect("every tick is answered");
        assert_eq!(cmd.sensor_timestamp_ns, tick * 1_000_000);
        assert!(cmd.tau_m_nm.is_finite() && cmd.tau_m_nm != 0.0, "{cmd:?}");
        assert!(cmd.seq > first.seq);
    }

    // The queryable answers JSON on its own key.
    let replies = session
        .get(keys.info(j1))
        .timeout(Duration::from_secs(10))
        .wait()
        .unwrap();
    let reply = replies.recv_timeout(WAIT).unwrap().expect("an .info reply");
    let info_sample = reply.result().unwrap();
    assert_eq!(info_sample.key_expr().as_str(), keys.info(j1));
    assert_eq!(
        info_sample.encoding(),
        &zenoh::bytes::Encoding::APPLICATION_JSON
    );
    let info: AgentInfo = serde_json::from_slice(&info_sample.payload().to_bytes()).unwrap();
    assert_eq!(info.joint, j1);
    assert_eq!(info.law, "jtf1");
    assert_eq!(info.timing, "lockstep");
    let gains = GainsInForce::deserialize(&info.gains_in_force)
        .unwrap_or_else(|e| panic!("gains_in_force: {e}: {info:?}"));
    assert!(gains.paper.k1.is_finite(), "{info:?}");
    // `status.status` is a string: reading the info as an AgentInfo checked it.

    // State reports arrive (binary, every 4 samples).
    let state = states
        .recv_timeout(WAIT)
        .unwrap()
        .expect("a JointState report");
    let state: JointState = decode(&state.payload().to_bytes()).unwrap();
    assert_eq!(state.joint, j1);

    // Up to --max-samples, then the agent stops by itself and prints its summary.
    while tick + 1 < max_samples + 5 {
        tick += 1;
        sensor
            .put(encode(&sample(j1, tick)).unwrap())
            .wait()
            .unwrap();
        if agent.0.as_mut().unwrap().try_wait().unwrap().is_some() {
            break;
        }
        let _ = wait_for_tick(tick, Duration::from_secs(2));
    }
    let deadline = Instant::now() + WAIT;
    let mut child = agent.0.take().unwrap();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("agent did not stop after --max-samples");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let (stdout, stderr) = outputs(&mut child);
    assert!(status.success(), "{status}: {stderr}");
    assert!(stderr.contains("joint-agent J1: actuator ag1"), "{stderr}");
    let (summary, text) = summary_of(&stdout);
    assert_eq!(summary.core.samples, max_samples, "{text}");
    assert_eq!(summary.core.faults.get("StaleSensor"), Some(&0), "{text}");
    // Every sample was answered, each one's answer time recorded.
    assert_eq!(summary.answer_us.count, max_samples, "{text}");
    assert_ordered_answer_times(&summary.answer_us, &text);

    // Its token is gone once it has exited.
    let deadline = Instant::now() + WAIT;
    loop {
        let replies = session
            .liveliness()
            .get(keys.alive_agent(j1))
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        if replies
            .recv_timeout(Duration::from_secs(2))
            .ok()
            .flatten()
            .is_none()
        {
            break;
        }
        assert!(Instant::now() < deadline, "token still there");
        std::thread::sleep(Duration::from_millis(100));
    }
    session.close().wait().unwrap();
}

#[test]
fn a_rejected_design_refuses_to_start_with_one_line() {
    let out = Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .args([
            "run",
            "--joint",
            "J1",
            "--design",
            "continuous",
            "--period",
            "0.02",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("design rejected for J1"), "{stderr}");
    assert!(stderr.contains("unstable"), "{stderr}");
}

/// `--step-on receive-thread`: the step runs in zenoh's receive callback. In real time
/// every fresh sample sent one period apart is answered for its own tick; of samples
/// held back for 20 periods and then sent at once (a backlog) only the newest is
/// stepped, the others are counted as skipped (the slower-path case is
/// `freshness::tests`);
/// the time-keeping thread still ends the loop (`--max-samples`), and the exit leaves
/// zero torque.
#[test]
fn stepping_on_the_receive_thread_answers_fresh_samples_sheds_late_ones_and_ends() {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = ZenohArgs {
        listen: vec![endpoint.clone()],
        ..ZenohArgs::default()
    }
    .open(Role::Hub)
    .unwrap();
    let keys = Keys::default();
    let j2: JointId = "J2".parse().unwrap();
    let commands = session
        .declare_subscriber(keys.command(j2))
        .with(FifoChannel::new(4096))
        .wait()
        .unwrap();
    let sensor = session.declare_publisher(keys.sensor(j2)).wait().unwrap();
    let max_samples = 300u64;
    let child = Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .args(["run", "--joint", "J2", "--timing", "realtime"])
        .args(["--step-on", "receive-thread", "--setpoint", "const:5"])
        .args(["--summary", "--max-samples", &max_samples.to_string()])
        .args(["--duration", "60", "-e", &endpoint])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut agent = Reaper(Some(child));

    // Until the agent's subscriber has reached us, samples go nowhere.
    let deadline = Instant::now() + WAIT;
    while !sensor.matching_status().wait().unwrap().matching() {
        assert!(Instant::now() < deadline, "the agent never subscribed");
        std::thread::sleep(Duration::from_millis(50));
    }
    // One sample a period, stamped as a plant stamps it (its send time on our clock).
    let epoch = Instant::now();
    let (backlog_from, backlog_len) = (100u64, 20u64);
    let mut held = Vec::new();
    let mut answered = std::collections::BTreeSet::new();
    let mut last_command = None;
    let mut tick = 0u64;
    let deadline = Instant::now() + WAIT;
    while agent.0.as_mut().unwrap().try_wait().unwrap().is_none() {
        assert!(
            Instant::now() < deadline,
            "the agent did not stop by itself"
        );
        let mut s = sample(j2, tick);
        s.timestamp_ns = u64::try_from(epoch.elapsed().as_nanos()).unwrap();
        if (backlog_from..backlog_from + backlog_len).contains(&tick) {
            // Held back, as a stalled link holds them, then sent at once.
            held.push(s);
        } else {
            for h in held.drain(..) {
                sensor.put(encode(&h).unwrap()).wait().unwrap();
            }
            sensor.put(encode(&s).unwrap()).wait().unwrap();
        }
        tick += 1;
        let next = Instant::now() + Duration::from_millis(1);
        while let Ok(Some(s)) =
            commands.recv_timeout(next.saturating_duration_since(Instant::now()))
        {
            let cmd: MotorCommand = decode(&s.payload().to_bytes()).unwrap();
            assert_eq!(cmd.joint, j2);
            assert!(cmd.tau_m_nm.is_finite(), "{cmd:?}");
            if cmd.sensor_seq > 0 {
                answered.insert(cmd.sensor_tick);
            }
            last_command = Some(cmd);
        }
    }
    // What was still in flight at the exit.
    while let Ok(Some(s)) = commands.recv_timeout(Duration::from_millis(500)) {
        last_command = Some(decode(&s.payload().to_bytes()).unwrap());
    }
    let mut child = agent.0.take().unwrap();
    let status = child.wait().unwrap();
    let (stdout, stderr) = outputs(&mut child);
    assert!(status.success(), "{status}: {stderr}");
    assert!(
        stderr.contains("stepping on the receive thread"),
        "{stderr}"
    );
    assert!(
        stderr.contains("control loop ended at --max-samples after 300 samples"),
        "{stderr}"
    );
    let (typed, summary) = summary_of(&stdout);
    assert_eq!(typed.core.samples, max_samples, "{summary}");
    // The held samples were 1 to 20 periods late when they went out: each replaced the
    // one before it, unstepped, and the fresh sample behind them replaced the last; a
    // time-keeping visit (once a period) that fell inside the burst may have stepped one
    // or two of them. On a loaded machine a fresh sample may also be late and replaced,
    // but every stepped one was answered for its own tick.
    let shed = typed.shell.sensor_skipped_late;
    assert!(shed >= backlog_len - 3, "{summary}");
    // Answer times are of samples stepped on arrival, not of the late ones a visit
    // stepped (one or two of the backlog on a quiet machine; a loaded one makes fresh
    // samples late too): every sample is one or the other.
    let timed = typed.answer_us.count;
    let stepped_late = typed.shell.sensor_stepped_late;
    assert_eq!(timed + stepped_late, max_samples, "{summary}");
    assert_ordered_answer_times(&typed.answer_us, &summary);
    let stepped_of_backlog = (backlog_from..backlog_from + backlog_len)
        .filter(|t| answered.contains(t))
        .count();
    assert!(
        stepped_of_backlog <= 2,
        "{stepped_of_backlog} of the backlog stepped: {summary}"
    );
    assert_eq!(answered.len() as u64, max_samples, "{summary}");
    assert_eq!(
        answered.last().copied(),
        Some(max_samples + shed - 1),
        "{summary}"
    );
    let last = last_command.expect("commands came back");
    assert_eq!(last.tau_m_nm, 0.0, "the exit leaves zero torque: {last:?}");
}

#[test]
fn stepping_on_the_receive_thread_is_refused_in_lockstep() {
    let out = Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .args(["run", "--joint", "J1", "--timing", "lockstep"])
        .args(["--step-on", "receive-thread", "-e", "tcp/127.0.0.1:9"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--step-on receive-thread is for --timing realtime only"),
        "{stderr}"
    );
}

/// The agent's answer-time percentiles are present and ordered.
fn assert_ordered_answer_times(a: &LatencySummary, summary: &str) {
    let f = |k: &str, v: Option<f64>| v.unwrap_or_else(|| panic!("no answer_us.{k}: {summary}"));
    let (p50, p99, max) = (
        f("p50_us", a.p50_us),
        f("p99_us", a.p99_us),
        f("max_us", a.max_us),
    );
    assert!(0.0 < p50 && p50 <= p99 && p99 <= max, "{summary}");
}
