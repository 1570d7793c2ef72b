//! Access control as real processes: the supervised system (sim-plant, four joint-agents,
//! the supervisor) started with the shipped role configurations of `config/security/`
//! (mutually authenticated TLS, the one ACL every process enforces) and certificates
//! made at test time by the shipped `gen-certs.sh` into a temporary directory (test-only
//! keys, deleted afterwards). It shows that
//!
//! 1. the system runs normally with the right certificates, in lockstep;
//! 2. a session whose certificate is not signed by the system's CA (even one with the
//!    CN `supervisor`) cannot connect at all, nor can a plain-TCP session;
//! 3. a session with a valid certificate of the wrong role (`monitor`, a client of the
//!    hub as deployed) reads the supervisor's status and the info queryables, but its
//!    setpoint, motor command and e-stop puts and its operator e-stop query have no
//!    effect: the agents' and the plant's counters show that nothing arrived and the
//!    supervisor stays running, although the monitor's publishers match the subscribers
//!    (the messages really left it, for the hub, which drops them by the ACL); the same
//!    e-stop from the supervisor's identity then stops the system.
//!
//! Needs `openssl` (the certificates) like any deployment.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use protocol::status::agent::AgentInfo;
use protocol::status::plant::{PlantInfo, RunSummary};
use protocol::status::supervisor::{
    OperatorReply, StopCause, SupervisorMode, SupervisorStatus, SupervisorSummary,
};
use protocol::{JointId, MotorCommand, Setpoint, SupervisorCommand, SystemConfig};
use rehabexos_tests::procs::{Proc, binary, free_port};
use rehabexos_tests::system::{agent_summary, finish, typed};
use serde::de::DeserializeOwned;
use zenoh::Wait;
use zenoh_driver::{Role, ZenohArgs};

const ROLES: [&str; 4] = ["supervisor", "agent", "plant", "monitor"];
const JOINTS: [&str; 4] = ["J1", "J2", "J3", "J4"];

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A deployment in a temporary directory: the shipped role files and certificates from
/// the shipped script; plus `foreign/`, the same supervisor file with certificates of
/// another CA (CN `supervisor` too).
struct Deployment {
    dir: PathBuf,
}

fn gen_certs(out: &Path, envs: &[(&str, &str)]) {
    rehabexos_tests::procs::gen_certs(out, envs).unwrap_or_else(|e| panic!("{e}"));
}

impl Deployment {
    fn new(name: &str) -> Deployment {
        let dir = std::env::temp_dir().join(format!("rehabexos-acl-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        for sub in ["certs", "foreign/certs"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        for role in ROLES {
            std::fs::copy(
                repo().join(format!("config/security/{role}.json5")),
                dir.join(format!("{role}.json5")),
            )
            .unwrap();
        }
        gen_certs(&dir.join("certs"), &[]);
        std::fs::copy(
            dir.join("supervisor.json5"),
            dir.join("foreign/supervisor.json5"),
        )
        .unwrap();
        gen_certs(
            &dir.join("foreign/certs"),
            &[("NAMES", "supervisor"), ("CA_CN", "intruder-ca")],
        );
        Deployment { dir }
    }

    fn config(&self, role: &str) -> PathBuf {
        self.dir.join(format!("{role}.json5"))
    }

    fn cert_args(&self, name: &str) -> Vec<String> {
        let certs = self.dir.join("certs");
        vec![
            "--tls-cert".into(),
            certs.join(format!("{name}.pem")).display().to_string(),
            "--tls-key".into(),
            certs.join(format!("{name}.key")).display().to_string(),
        ]
    }

    /// A copy of `config` (relative to the deployment) that makes `zenoh::open` fail
    /// when it cannot connect within 5 s instead of retrying in the background, so a
    /// refused connection is an error the test can see.
    fn must_connect(&self, config: &str) -> PathBuf {
        let from = self.dir.join(config);
        let text = std::fs::read_to_string(&from).unwrap();
        let marker = "retry: {";
        assert!(text.contains(marker));
        let text = text.replacen(
            marker,
            "timeout_ms: 5000, exit_on_failure: true, retry: {",
            1,
        );
        let to = from.with_file_name(format!(
            "must-connect-{}",
            from.file_name().unwrap().to_string_lossy()
        ));
        std::fs::write(&to, text).unwrap();
        to
    }
}

impl Drop for Deployment {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

/// The system over TLS, every process with its role's file; lockstep.
struct Secured {
    hub: String,
    plant: Option<Proc>,
    supervisor: Option<Proc>,
    agents: Vec<(String, Option<Proc>)>,
}

const STATE_EVERY: u64 = 4;

/// The plant alone (the hub), in lockstep for `duration_s`: it waits for the members.
fn start_plant(dep: &Deployment, duration_s: f64) -> Secured {
    let port = free_port();
    let hub = format!("tls/127.0.0.1:{port}");
    let mut plant = Command::new(binary("sim-plant"));
    plant
        .args(["run", "--scenario", "arm-hold", "--timing", "lockstep"])
        .args([
            "--seed",
            "1",
            "--duration",
            &duration_s.to_string(),
            "--summary",
        ])
        .args([
            "--lockstep-timeout-ms",
            "5000",
            "--wait-for-agents-ms",
            "60000",
        ])
        .args(["--supervisor-every", &STATE_EVERY.to_string()])
        .arg("-c")
        .arg(dep.config("plant"))
        .args(["-l", &hub]);
    Secured {
        hub,
        plant: Some(Proc::spawn("sim-plant", plant)),
        supervisor: None,
        agents: Vec::new(),
    }
}

/// The supervisor and the four agents, connected to the running plant.
fn start_members(system: &mut Secured, dep: &Deployment, duration_s: f64) {
    let hub = system.hub.clone();
    let ticks = (duration_s * 1000.0).round() as u64;
    let last = (ticks.saturating_sub(1) / STATE_EVERY) * STATE_EVERY;
    let mut supervisor = Command::new(binary("supervisor"));
    supervisor
        .args(["run", "--timing", "lockstep", "--summary"])
        .args(["--lockstep-timeout-ms", "5000"])
        .args(["--until-tick", &last.to_string()])
        .arg("-c")
        .arg(dep.config("supervisor"))
        .args(["-e", &hub]);
    system.supervisor = Some(Proc::spawn("supervisor", supervisor));

    let config = SystemConfig::embedded().unwrap();
    system.agents = JOINTS
        .iter()
        .map(|joint| {
            let mut agent = Command::new(binary("joint-agent"));
            agent
                .args(["run", "--joint", joint, "--timing", "lockstep", "--summary"])
                .args(["--state-every", &STATE_EVERY.to_string()])
                .args(["--max-samples", &ticks.to_string()])
                .args(["--lockstep-timeout-ms", "5000"])
                .arg("-c")
                .arg(dep.config("agent"))
                .args(dep.cert_args(&format!("agent-{joint}")))
                .args(["-e", &hub]);
            if config.joint_actuator(joint).unwrap().friction.is_some() {
                agent.arg("--friction-model");
            }
            (
                (*joint).to_owned(),
                Some(Proc::spawn(&format!("joint-agent {joint}"), agent)),
            )
        })
        .collect();
}

/// A session of the test process with `config` (a role file), connected to the hub: a
/// member of the peer mesh.
fn session(config: &Path, hub: &str) -> Result<zenoh::Session, String> {
    ZenohArgs {
        zenoh_config: Some(config.to_path_buf()),
        connect: vec![hub.to_owned()],
        ..ZenohArgs::default()
    }
    .open(Role::Member)
    .map_err(|e| e.to_string())
}

/// A peer session with the role file `config` (relative to the deployment), retried
/// (bounded) until the plant listens.
fn peer_session(dep: &Deployment, config: &str, hub: &str) -> zenoh::Session {
    let give_up = Instant::now() + Duration::from_secs(60);
    loop {
        match session(&dep.must_connect(config), hub) {
            Ok(session) => return session,
            Err(err) if Instant::now() < give_up => {
                eprintln!("the {config} session did not open yet: {err}");
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(err) => panic!("no {config} session connected to {hub}: {err}"),
        }
    }
}

/// The operator's e-stop request from `session`, as `supervisor estop` sends it: the
/// supervisor's JSON answer, or why there was none within `timeout`.
fn ask_estop(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<serde_json::Value, zenoh_driver::session::AskError> {
    let request = protocol::encode(&protocol::OperatorRequest {
        seq: 1,
        timestamp_ns: 1,
        action: protocol::OperatorAction::EStop,
    })
    .unwrap();
    zenoh_driver::session::ask_json(
        session,
        &protocol::Keys::default().supervisor_operator(),
        Some(&request),
        timeout,
        Duration::from_millis(500),
        "supervisor",
    )
}

/// The first JSON answer on `key` within `timeout`, read as its document `T` (panics if
/// it does not read).
fn ask<T: DeserializeOwned>(session: &zenoh::Session, key: &str, timeout: Duration) -> Option<T> {
    zenoh_driver::session::ask_json(
        session,
        key,
        None,
        timeout,
        Duration::from_millis(500),
        "process",
    )
    .ok()
    .map(|answer| typed(&format!("the answer on {key}"), &answer))
}

/// Sessions without the right credentials cannot connect at all; the right ones can.
#[test]
fn only_sessions_with_a_certificate_of_the_ca_can_connect() {
    let dep = Deployment::new("connect");
    let system = start_plant(&dep, 5.0);
    let keys = protocol::Keys::default();

    // Control: a valid certificate (the monitor's) connects and reads the plant's info.
    let monitor = peer_session(&dep, "monitor.json5", &system.hub);
    let info: Option<PlantInfo> = ask(&monitor, &keys.plant_info(), Duration::from_secs(30));
    assert!(
        info.is_some(),
        "the monitor could not read the plant's info"
    );
    let _ = monitor.close().wait();

    // A certificate of another CA, with the CN `supervisor`: the handshake fails.
    let started = Instant::now();
    let err = session(&dep.must_connect("foreign/supervisor.json5"), &system.hub)
        .expect_err("a certificate of another CA must not connect");
    eprintln!("foreign CA refused after {:?}: {err}", started.elapsed());

    // Plain TCP to the TLS port: no zenoh session either.
    let plain = dep.dir.join("plain.json5");
    std::fs::write(
        &plain,
        r#"{ mode: "peer", listen: { endpoints: [] },
             connect: { endpoints: [], timeout_ms: 5000, exit_on_failure: true },
             scouting: { multicast: { enabled: false } } }"#,
    )
    .unwrap();
    let tcp_hub = system.hub.replacen("tls/", "tcp/", 1);
    let err = session(&plain, &tcp_hub)
        .expect_err("a plain-TCP session must not connect to the TLS port");
    eprintln!("plain TCP refused: {err}");
    drop(system);
}

fn publish(session: &zenoh::Session, key: String) -> zenoh::pubsub::Publisher<'static> {
    session.declare_publisher(key).wait().unwrap()
}

/// Waits (bounded) until the publisher knows a matching subscriber: a put then really
/// leaves this session for it.
fn wait_matching(publisher: &zenoh::pubsub::Publisher<'_>, timeout: Duration) {
    let give_up = Instant::now() + timeout;
    while !publisher
        .matching_status()
        .wait()
        .is_ok_and(|s| s.matching())
    {
        assert!(
            Instant::now() < give_up,
            "no subscriber ever matched {}",
            publisher.key_expr()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_monitor_reads_everything_but_cannot_command_the_system() {
    let dep = Deployment::new("monitor");
    let duration_s = 10.0;
    let mut system = start_plant(&dep, duration_s);
    let keys = protocol::Keys::default();
    let j1: JointId = "J1".parse().unwrap();
    let j2: JointId = "J2".parse().unwrap();

    // The monitor, and the operator with the supervisor's identity, are peers of the
    // mesh for the whole run, joined before the members start: a peer that joins and
    // leaves while the lockstep loop runs disturbs the mesh's routes for seconds
    // (docs/security.md), so neither is a short-lived tool here.
    let monitor = peer_session(&dep, "monitor.json5", &system.hub);
    let operator_session = peer_session(&dep, "supervisor.json5", &system.hub);
    start_members(&mut system, &dep, duration_s);

    // (1) and (3, reading) the monitor follows the supervisor's status.
    let status = monitor
        .declare_subscriber(keys.supervisor_status())
        .with(zenoh::handlers::FifoChannel::new(64))
        .wait()
        .unwrap();
    let wait_status =
        |timeout: Duration, done: &dyn Fn(&SupervisorStatus) -> bool| -> Option<SupervisorStatus> {
            let give_up = Instant::now() + timeout;
            while Instant::now() < give_up {
                if let Ok(Some(sample)) = status.recv_timeout(Duration::from_millis(200))
                    && let Ok(text) = sample.payload().try_to_string()
                {
                    let s: SupervisorStatus = serde_json::from_str(&text).unwrap_or_else(|e| {
                        panic!("the supervisor's status does not read as its document: {e}\n{text}")
                    });
                    if done(&s) {
                        return Some(s);
                    }
                }
            }
            None
        };
    let running = wait_status(Duration::from_secs(120), &|s| s.time_s > 1.5)
        .expect("the secured system never got going");
    assert_eq!(running.mode, SupervisorMode::Running, "{running:?}");
    assert!(
        ask::<AgentInfo>(&monitor, &keys.info(j1), Duration::from_secs(20)).is_some(),
        "the monitor cannot read J1's info"
    );
    let info = ask::<SupervisorStatus>(&monitor, &keys.supervisor_info(), Duration::from_secs(20))
        .expect("the monitor cannot read the supervisor's info (what `supervisor status` asks)");
    assert_eq!(info.mode, SupervisorMode::Running, "{info:?}");

    // (3, commanding) forged messages on the three command keys, from publishers that
    // match the real subscribers.
    let setpoint_pub = publish(&monitor, keys.setpoint(j1));
    let command_pub = publish(&monitor, keys.command(j1));
    let estop_pub = publish(&monitor, keys.supervisor_command());
    for p in [&setpoint_pub, &command_pub, &estop_pub] {
        wait_matching(p, Duration::from_secs(30));
    }
    // Each would be counted if it arrived: a setpoint for J2 on J1's key (the agent's
    // setpoint_wrong_joint), a motor command for J2 on J1's key (the plant's
    // key_mismatch), undecodable bytes on both (decode errors), and an e-stop to every
    // joint (every agent's EStop fault, and the supervisor out of running).
    let forged_setpoint = protocol::encode(&Setpoint {
        joint: j2,
        seq: 1_000_000,
        timestamp_ns: 1,
        tau_l_d_nm: 30.0,
        tau_g_nm: 0.0,
        tau_s_d_dot_nm_per_s: None,
        link_inertia_kg_m2: None,
    })
    .unwrap();
    let forged_command = protocol::encode(&MotorCommand {
        joint: j2,
        seq: 1_000_000,
        timestamp_ns: 1,
        tau_m_nm: 40.0,
        sensor_seq: 0,
        sensor_tick: 0,
        sensor_timestamp_ns: 0,
    })
    .unwrap();
    let forged_estop = protocol::encode(&SupervisorCommand {
        joint: None,
        seq: 1_000_000,
        timestamp_ns: 1,
        command: protocol::Command::EStop,
    })
    .unwrap();
    for _ in 0..5 {
        setpoint_pub.put(forged_setpoint.clone()).wait().unwrap();
        setpoint_pub.put(vec![0xffu8; 7]).wait().unwrap();
        command_pub.put(forged_command.clone()).wait().unwrap();
        command_pub.put(vec![0xffu8; 7]).wait().unwrap();
        estop_pub.put(forged_estop.clone()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    // The operator's e-stop query (what `supervisor estop` sends) with the monitor's
    // identity: the supervisor never sees it, so there is no answer.
    let refused = ask_estop(&monitor, Duration::from_secs(3));
    assert!(
        matches!(
            refused,
            Err(zenoh_driver::session::AskError::NoAnswer { .. })
        ),
        "{refused:?}"
    );
    let after = wait_status(Duration::from_secs(5), &|_| true)
        .map(|s| s.time_s)
        .unwrap_or(0.0);
    let later = wait_status(Duration::from_secs(120), &|s| s.time_s > after + 1.0)
        .expect("the system stopped after the monitor's attempts");
    assert_eq!(
        later.mode,
        SupervisorMode::Running,
        "the monitor's messages had an effect: {later:?}"
    );

    // The same e-stop from the supervisor's identity: the channel is live.
    let answer = ask_estop(&operator_session, Duration::from_secs(20))
        .expect("the supervisor did not answer its own identity's e-stop");
    let reply: OperatorReply = typed("the e-stop reply", &answer);
    assert!(reply.ok, "{reply:?}");
    let stopped = wait_status(Duration::from_secs(60), &|s| {
        s.mode != SupervisorMode::Running
    });
    assert!(
        stopped
            .as_ref()
            .is_some_and(|s| s.mode == SupervisorMode::EStop),
        "{stopped:?}"
    );

    drop(status);
    drop((setpoint_pub, command_pub, estop_pub));
    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    eprintln!("{plant_err}{sup_err}");
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, (duration_s * 1000.0) as u64, "{plant}");
    assert_eq!(run.input.undecodable, 0, "{plant}\n{plant_err}");
    assert_eq!(run.input.key_mismatch, 0, "{plant}\n{plant_err}");
    let sup_status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    let estops = sup_status
        .detections
        .iter()
        .filter(|d| d.cause == StopCause::EStop)
        .count();
    assert_eq!(estops, 1, "{sup}");
    for (joint, p) in system.agents.iter_mut() {
        let (summary, err) = finish(p.take().unwrap(), Duration::from_secs(30));
        eprintln!("{err}");
        let agent = agent_summary(&summary);
        let c = &agent.core.counters;
        eprintln!("{joint}: {c:?}");
        for (counter, count) in [
            ("setpoint_wrong_joint", c.setpoint_wrong_joint),
            ("setpoint_replayed", c.setpoint_replayed),
            ("setpoint_not_finite", c.setpoint_not_finite),
            ("command_replayed", c.command_replayed),
        ] {
            assert_eq!(count, 0, "{joint} {counter}: {summary}");
        }
        for (counter, count) in [
            ("setpoint_decode_errors", agent.shell.setpoint_decode_errors),
            ("command_decode_errors", agent.shell.command_decode_errors),
        ] {
            assert_eq!(count, 0, "{joint} {counter}: {summary}");
        }
        assert!(
            agent.core.faults.get("EStop").copied().unwrap_or(0) >= 1,
            "{joint}: the supervisor's e-stop did not arrive: {summary}"
        );
        assert!(c.setpoints > 0, "{summary}");
    }
    // The test's peers leave only now, with the run over.
    let _ = monitor.close().wait();
    let _ = operator_session.close().wait();
}
