//! The supervised system as real processes, for the multi-process tests: sim-plant, one
//! joint-agent per joint of the scenario and the supervisor, in lockstep or real time,
//! with a prefix of their own (so concurrent tests never hear each other). Where each
//! process runs and which endpoints it uses is a [`Placement`]: by default every process
//! on this machine's loopback around a free port ([`Placement::loopback`]); a test may
//! put each process in a network namespace of its own, listening on that namespace's
//! address ([`Node`]). Every child is killed when the [`System`] is dropped.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use protocol::Pacing;
use protocol::status::agent::AgentSummary;
use protocol::status::supervisor::{SupervisorMode, SupervisorStatus};
use serde::de::DeserializeOwned;

use crate::procs::{Proc, binary, free_port};

/// What to start.
#[derive(Debug, Clone)]
pub struct SystemSpec {
    pub scenario: String,
    pub joints: Vec<String>,
    pub timing: Pacing,
    /// Simulated (lockstep) or wall-clock (real time) seconds the plant runs.
    pub duration_s: f64,
    pub seed: u64,
    /// The plant's trace, if wanted.
    pub trace_csv: Option<PathBuf>,
    /// Plant ticks per supervisor step in lockstep (the agents' `--state-every`).
    pub state_every: u32,
    /// The agents whose actuator has a friction model in the configuration cancel it
    /// (paper eq. 5); AG2's friction is not known, so J3 runs without.
    pub friction_model: bool,
    /// A configuration file for every process (default: the embedded one).
    pub config: Option<PathBuf>,
    /// Extra flags for `supervisor run` (e.g. `--start-exercise`).
    pub supervisor_args: Vec<String>,
    /// Extra flags for every process's `run`: the plant, the agents and the supervisor
    /// (e.g. `--rt-priority 5`).
    pub process_args: Vec<String>,
}

impl SystemSpec {
    fn config_args(&self) -> Vec<std::ffi::OsString> {
        match &self.config {
            Some(path) => vec!["--config".into(), path.clone().into_os_string()],
            None => Vec::new(),
        }
    }

    pub fn new(scenario: &str, timing: Pacing, duration_s: f64) -> Self {
        Self {
            scenario: scenario.to_owned(),
            joints: ["J1", "J2", "J3", "J4"].map(String::from).to_vec(),
            timing,
            duration_s,
            seed: 1,
            trace_csv: None,
            state_every: 4,
            friction_model: true,
            config: None,
            supervisor_args: Vec::new(),
            process_args: Vec::new(),
        }
    }

    /// Every process of the run under SCHED_FIFO at `priority` (`--rt-priority`), as a
    /// deployment runs them, where this machine permits it (the build's probe, which asks
    /// for up to 7); the priority in force, `None` where it is not permitted.
    pub fn rt_priority_where_permitted(&mut self, priority: u8) -> Option<u8> {
        if !cfg!(rehabexos_sched_fifo) {
            return None;
        }
        self.process_args = vec!["--rt-priority".to_owned(), priority.to_string()];
        Some(priority)
    }

    /// Plant ticks of the run at 1 kHz.
    pub fn ticks(&self) -> u64 {
        (self.duration_s * 1000.0).round() as u64
    }
}

/// Where one process runs: in a network namespace (`ip netns exec NETNS`) or in this
/// one, and the endpoint it listens on besides its role's default.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Node {
    /// The network namespace to run in; `None`: the test's own.
    pub netns: Option<String>,
    /// `-l ENDPOINT` for the process, e.g. `tcp/10.213.0.3:0`: the plant listens on it
    /// as well as on the hub; every other process listens on it instead of its default
    /// (`tcp/127.0.0.1:0`). In a namespace of its own a process must listen on an
    /// address the others can reach, or the gossip cannot build the direct mesh.
    pub listen: Option<String>,
    /// `-e ENDPOINT` instead of the placement's hub (not for the plant): e.g. a
    /// fault-injecting relay in front of the hub.
    pub connect: Option<String>,
    /// The node's name in the placement's deployment file ([`Placement::deployment`]).
    pub name: Option<String>,
}

impl Node {
    /// A process in network namespace `netns` listening on `listen`.
    pub fn in_netns(netns: &str, listen: &str) -> Node {
        Node {
            netns: Some(netns.to_owned()),
            listen: Some(listen.to_owned()),
            connect: None,
            name: None,
        }
    }

    /// A command that runs `program` on this node.
    pub fn command(&self, program: &Path) -> Command {
        match &self.netns {
            Some(netns) => {
                // `ip netns exec` execs the program (no fork), so killing the child kills
                // the program itself.
                let mut cmd = Command::new("ip");
                cmd.args(["netns", "exec", netns]).arg(program);
                cmd
            }
            None => Command::new(program),
        }
    }

    fn listen_args(&self, cmd: &mut Command) {
        if let Some(listen) = &self.listen {
            cmd.args(["-l", listen]);
        }
    }
}

/// Where every process of the system runs and how they meet: the plant listens on
/// `hub`, every other process connects to it.
#[derive(Debug, Clone)]
pub struct Placement {
    /// The plant's endpoint, e.g. `tcp/127.0.0.1:PORT`.
    pub hub: String,
    /// The key-expression prefix of every process.
    pub prefix: String,
    pub plant: Node,
    pub supervisor: Node,
    /// The agents' nodes by joint name; a joint not in the map runs on the default node.
    pub agents: BTreeMap<String, Node>,
    /// A deployment file that gives every process its session flags (`--deployment FILE
    /// --node NAME`, each [`Node::name`]) instead of `hub`, `prefix` and the nodes'
    /// endpoints; the processes' run flags stay on their command lines.
    pub deployment: Option<PathBuf>,
    /// Where [`System::operator`] runs its supervisor commands.
    pub operator: Node,
}

impl Placement {
    /// Every process on this machine's loopback, the plant on a free port, the others on
    /// their default listen endpoint; the prefix is made from the port.
    pub fn loopback() -> Placement {
        let port = free_port();
        Placement {
            hub: format!("tcp/127.0.0.1:{port}"),
            prefix: format!("rxsys{port}"),
            plant: Node::default(),
            supervisor: Node::default(),
            agents: BTreeMap::new(),
            operator: Node::default(),
            deployment: None,
        }
    }

    /// The node of `joint`'s agent.
    pub fn agent(&self, joint: &str) -> Node {
        self.agents.get(joint).cloned().unwrap_or_default()
    }
}

/// The running processes.
pub struct System {
    pub hub: String,
    pub prefix: String,
    pub placement: Placement,
    pub plant: Option<Proc>,
    /// Agents in the order of [`SystemSpec::joints`].
    pub agents: Vec<(String, Option<Proc>)>,
    pub supervisor: Option<Proc>,
}

impl System {
    /// A session of a test tool on this system: connected to its hub, with its keys.
    pub fn open_session(&self) -> Result<(protocol::Keys, zenoh::Session), String> {
        open_member_session(&self.hub, &self.prefix)
    }

    /// [`System::start_at`] on loopback ([`Placement::loopback`]).
    pub fn start(spec: &SystemSpec) -> System {
        System::start_at(spec, Placement::loopback())
    }

    /// Starts the plant, the supervisor and the agents where `placement` puts them (the
    /// plant waits for the others in lockstep, and the others retry connecting to it, so
    /// the order does not matter).
    pub fn start_at(spec: &SystemSpec, placement: Placement) -> System {
        let plant = Proc::spawn("sim-plant", plant_command(spec, &placement));
        let supervisor = Proc::spawn("supervisor", supervisor_command(spec, &placement));
        let agents = spec
            .joints
            .iter()
            .map(|joint| {
                let agent = agent_command(spec, &placement, joint);
                (
                    joint.clone(),
                    Some(Proc::spawn(&format!("joint-agent {joint}"), agent)),
                )
            })
            .collect();
        System {
            hub: placement.hub.clone(),
            prefix: placement.prefix.clone(),
            placement,
            plant: Some(plant),
            agents,
            supervisor: Some(supervisor),
        }
    }

    /// Runs `supervisor <args>` against this system (an operator command), on the
    /// placement's operator node.
    pub fn operator(&self, args: &[&str]) -> (bool, String, String) {
        let node = &self.placement.operator;
        // A client of the hub, as the operator tools are by default: no `-l`, so it does
        // not join the mesh (which stalls the real-time loops on two cores).
        let mut cmd = node.command(&binary("supervisor"));
        cmd.args(args);
        if !deployment_args(&mut cmd, &self.placement, node) {
            cmd.args(["-e", &self.hub, "--prefix", &self.prefix]);
            insecure_off_loopback(&mut cmd, &self.hub, None);
        }
        let out = cmd.output();
        match out {
            Ok(o) => (
                o.status.success(),
                String::from_utf8_lossy(&o.stdout).into_owned(),
                String::from_utf8_lossy(&o.stderr).into_owned(),
            ),
            Err(e) => (false, String::new(), e.to_string()),
        }
    }
}

/// The Zenoh flags every process of `placement` takes: the hub (`-l` for the plant,
/// `-e` for the others) and the prefix.
fn zenoh_args(cmd: &mut Command, placement: &Placement, node: &Node, listen: bool) {
    if deployment_args(cmd, placement, node) {
        return;
    }
    let hub = match (&node.connect, listen) {
        (Some(connect), false) => connect,
        _ => &placement.hub,
    };
    cmd.args([
        if listen { "-l" } else { "-e" },
        hub,
        "--prefix",
        &placement.prefix,
    ]);
    insecure_off_loopback(cmd, hub, node.listen.as_deref());
}

/// `--deployment FILE --node NAME` when the placement has a deployment file.
fn deployment_args(cmd: &mut Command, placement: &Placement, node: &Node) -> bool {
    let Some(file) = &placement.deployment else {
        return false;
    };
    cmd.arg("--deployment").arg(file);
    if let Some(name) = &node.name {
        cmd.args(["--node", name]);
    }
    true
}

/// `--insecure` for a process of a test placement whose plain TCP endpoints leave
/// loopback (the network-namespace tests): every process refuses that without it.
fn insecure_off_loopback(cmd: &mut Command, hub: &str, listen: Option<&str>) {
    let local = zenoh_driver::session::is_local_endpoint;
    if !local(hub) || listen.is_some_and(|l| !local(l)) {
        cmd.arg("--insecure");
    }
}

/// The `sim-plant run` of `spec` on its node (also to restart a killed plant).
pub fn plant_command(spec: &SystemSpec, placement: &Placement) -> Command {
    let mut plant = placement.plant.command(&binary("sim-plant"));
    plant
        .args(["run", "--scenario", &spec.scenario, "--timing"])
        .arg(spec.timing.as_str())
        .args(spec.config_args())
        .args(["--seed", &spec.seed.to_string()])
        .args(["--duration", &spec.duration_s.to_string(), "--summary"])
        .args([
            "--lockstep-timeout-ms",
            "5000",
            "--wait-for-agents-ms",
            "30000",
        ]);
    if spec.timing == Pacing::Lockstep {
        plant.args(["--supervisor-every", &spec.state_every.to_string()]);
    }
    if let Some(csv) = &spec.trace_csv {
        plant.arg("--trace-csv").arg(csv);
    }
    plant.args(&spec.process_args);
    zenoh_args(&mut plant, placement, &placement.plant, true);
    placement.plant.listen_args(&mut plant);
    plant
}

/// The `supervisor run` of `spec` on its node (also to restart a killed supervisor).
pub fn supervisor_command(spec: &SystemSpec, placement: &Placement) -> Command {
    let mut supervisor = placement.supervisor.command(&binary("supervisor"));
    supervisor
        .args(["run", "--timing", spec.timing.as_str(), "--summary"])
        .args(["--lockstep-timeout-ms", "5000"])
        .args(spec.config_args())
        .args(&spec.supervisor_args)
        .args(&spec.process_args);
    match spec.timing {
        Pacing::Lockstep => {
            let last = (spec.ticks().saturating_sub(1) / u64::from(spec.state_every))
                * u64::from(spec.state_every);
            supervisor.args(["--until-tick", &last.to_string()]);
        }
        Pacing::RealTime => {
            supervisor.args(["--duration", &(spec.duration_s + 2.0).to_string()]);
        }
    }
    zenoh_args(&mut supervisor, placement, &placement.supervisor, false);
    placement.supervisor.listen_args(&mut supervisor);
    supervisor
}

/// The `joint-agent run` of `joint` in `spec` on its node (also to restart a killed
/// agent).
pub fn agent_command(spec: &SystemSpec, placement: &Placement, joint: &str) -> Command {
    let config = protocol::SystemConfig::embedded().ok();
    let has_friction = config
        .as_ref()
        .and_then(|c| c.joint_actuator(joint).ok())
        .is_some_and(|a| a.friction.is_some());
    let node = placement.agent(joint);
    let mut agent = node.command(&binary("joint-agent"));
    agent
        .args(["run", "--joint", joint, "--timing", spec.timing.as_str()])
        .arg("--summary")
        .args(spec.config_args())
        .args(["--state-every", &spec.state_every.to_string()]);
    if spec.friction_model && has_friction {
        agent.arg("--friction-model");
    }
    match spec.timing {
        Pacing::Lockstep => {
            agent.args(["--max-samples", &spec.ticks().to_string()]);
            agent.args(["--lockstep-timeout-ms", "5000"]);
        }
        Pacing::RealTime => {
            agent.args(["--duration", &(spec.duration_s + 2.0).to_string()]);
        }
    }
    agent.args(&spec.process_args);
    zenoh_args(&mut agent, placement, &node, false);
    node.listen_args(&mut agent);
    agent
}

/// One of our documents (a summary line, a status) read as its typed struct
/// (`protocol::status::*`); panics naming `what`, with the JSON, if it does not read.
pub fn typed<T: DeserializeOwned>(what: &str, value: &serde_json::Value) -> T {
    T::deserialize(value)
        .unwrap_or_else(|e| panic!("{what} does not read as its document: {e}\n{value}"))
}

/// An agent's `--summary` line ([`finish`] of a `joint-agent run`) as its document.
pub fn agent_summary(value: &serde_json::Value) -> AgentSummary {
    typed("an agent's summary", value)
}

/// The last line of a process's stdout as JSON (the `--summary` line), to read with
/// [`typed`] as the process's document.
pub fn summary_line(stdout: &str) -> Option<serde_json::Value> {
    stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
}

/// Waits for a process and returns its summary, panicking with its stderr if it failed.
pub fn finish(proc: Proc, timeout: Duration) -> (serde_json::Value, String) {
    let name = proc.name.clone();
    let (status, out, err) = proc.wait(timeout);
    assert!(
        status.is_some_and(|s| s.success()),
        "{name} did not exit cleanly ({}): {err}\nits stdout: {out}",
        status.map_or_else(
            || String::from("still running at the timeout: sent SIGTERM, then killed"),
            |s| s.to_string()
        )
    );
    let summary = summary_line(&out).unwrap_or_else(|| panic!("{name} printed no summary: {err}"));
    (summary, err)
}

/// One row of the plant's trace CSV, the columns the system tests use.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantRow {
    pub tick: u64,
    pub joint: String,
    pub tau_s_true_nm: f64,
    pub theta_l_rad: f64,
    pub tau_m_cmd_nm: f64,
    pub tau_l_nm: f64,
    pub tau_g_nm: f64,
}

/// Reads the plant's trace (see `sim_plant::trace` for the columns).
pub fn read_trace(path: &Path) -> Result<Vec<PlantRow>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or("empty trace")?.split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or(format!("trace has no column {name}"))
    };
    let (tick, joint, tau_s, theta, tau_m, tau_l, tau_g) = (
        col("tick")?,
        col("joint")?,
        col("tau_s_true_nm")?,
        col("theta_l_rad")?,
        col("tau_m_cmd_nm")?,
        col("tau_l_nm")?,
        col("tau_g_nm")?,
    );
    let num = |f: &[&str], i: usize| -> Result<f64, String> {
        f.get(i)
            .ok_or("short row")?
            .parse::<f64>()
            .map_err(|e| e.to_string())
    };
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Ok(PlantRow {
                tick: f
                    .get(tick)
                    .ok_or("short row")?
                    .parse()
                    .map_err(|e: std::num::ParseIntError| e.to_string())?,
                joint: (*f.get(joint).ok_or("short row")?).to_owned(),
                tau_s_true_nm: num(&f, tau_s)?,
                theta_l_rad: num(&f, theta)?,
                tau_m_cmd_nm: num(&f, tau_m)?,
                tau_l_nm: num(&f, tau_l)?,
                tau_g_nm: num(&f, tau_g)?,
            })
        })
        .collect()
}

/// A plain member session of the test process on the system at `hub` under `prefix`,
/// and the system's keys (insecure off loopback: the tests' namespaces run plain TCP).
pub fn open_member_session(
    hub: &str,
    prefix: &str,
) -> Result<(protocol::Keys, zenoh::Session), String> {
    let zargs = zenoh_driver::ZenohArgs {
        connect: vec![hub.to_owned()],
        prefix: prefix.to_owned(),
        insecure: !zenoh_driver::session::is_local_endpoint(hub),
        ..zenoh_driver::ZenohArgs::default()
    };
    let keys = zargs.keys().map_err(|e| e.to_string())?;
    let session = zargs
        .open(zenoh_driver::Role::Member)
        .map_err(|e| e.to_string())?;
    Ok((keys, session))
}

/// The supervisor's status ([`SupervisorStatus`]), watched from the test process with
/// one Zenoh subscriber (loopback placements only): much lighter than starting an
/// operator CLI per poll, which on two cores slowed the very runs the tests time.
pub struct StatusWatch {
    // Dropped before the session (fields drop in order): a test that panics without
    // reading has a full queue, and zenoh's callback blocked on it would hold the
    // session's close.
    subscriber:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    session: zenoh::Session,
}

impl StatusWatch {
    pub fn open(system: &System) -> Result<StatusWatch, String> {
        use zenoh::Wait;
        let (keys, session) = system.open_session()?;
        let subscriber = session
            .declare_subscriber(keys.supervisor_status())
            .with(zenoh::handlers::FifoChannel::new(64))
            .wait()
            .map_err(|e| e.to_string())?;
        Ok(StatusWatch {
            subscriber,
            session,
        })
    }

    /// The first status within `timeout` for which `done` holds. Panics on a status that
    /// does not read as a [`SupervisorStatus`] (the document changed under the tests).
    pub fn wait_for(
        &self,
        timeout: Duration,
        done: impl Fn(&SupervisorStatus) -> bool,
    ) -> Option<SupervisorStatus> {
        let give_up = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < give_up {
            if let Ok(Some(sample)) = self.subscriber.recv_timeout(Duration::from_millis(200)) {
                let text = sample.payload().try_to_string().ok()?.to_string();
                let status: SupervisorStatus = serde_json::from_str(&text).unwrap_or_else(|e| {
                    panic!("the supervisor's status does not read as its document: {e}\n{text}")
                });
                if done(&status) {
                    return Some(status);
                }
            }
        }
        None
    }

    pub fn close(self) {
        use zenoh::Wait;
        drop(self.subscriber);
        let _ = self.session.close().wait();
    }
}

/// The operator's reset (`supervisor reset`), then the supervisor's statuses until it
/// runs again, at most 20 s; panics (naming `phase`) if it is refused or does not.
/// Returns the first status that shows the arm running again.
pub fn reset_until_running(
    system: &System,
    watch: &StatusWatch,
    phase: &str,
) -> protocol::status::supervisor::SupervisorStatus {
    let (ok, out, err) = system.operator(&["reset"]);
    assert!(ok, "{phase}: reset refused: {out} {err}");
    let last = std::cell::RefCell::new(None);
    let running = watch.wait_for(Duration::from_secs(20), |s| {
        *last.borrow_mut() = Some(s.clone());
        s.mode == SupervisorMode::Running
    });
    running.unwrap_or_else(|| {
        panic!(
            "{phase}: the reset ({out}) did not bring the arm back; the supervisor's last status: {:?}",
            last.borrow()
        )
    })
}

/// The rows of a trace grouped by joint, in tick order.
pub fn by_joint(rows: &[PlantRow]) -> std::collections::BTreeMap<String, Vec<&PlantRow>> {
    let mut map: std::collections::BTreeMap<String, Vec<&PlantRow>> =
        std::collections::BTreeMap::new();
    for r in rows {
        map.entry(r.joint.clone()).or_default().push(r);
    }
    map
}

/// How transparent one joint was from `from_tick` on: the user's torque on it (the
/// plant's true `tau_l`), the gravity it would otherwise carry, and how far the sensor
/// torque was from `tau_g` (the transparent setpoint, the model being the plant's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transparency {
    pub max_tau_l_nm: f64,
    pub rms_tau_l_nm: f64,
    pub max_tau_g_nm: f64,
    pub max_tracking_error_nm: f64,
}

impl Transparency {
    /// The transparency bounds every supervised-arm test holds a joint to. The user's
    /// torque in a transparent exoskeleton is the arm's inertia times the user's
    /// accelerations plus the torque loop's error (about 0.5 Nm of sensor noise); the
    /// arm's weight, which it would otherwise carry, is tau_g. Panics naming the joint.
    pub fn assert_transparent(&self, joint: &str) {
        assert!(
            self.max_tracking_error_nm < 3.0,
            "{joint}: tracking error {}",
            self.max_tracking_error_nm
        );
        assert!(
            self.max_tau_l_nm < 3.0,
            "{joint}: max |tau_l| {}",
            self.max_tau_l_nm
        );
        assert!(
            self.rms_tau_l_nm < 1.0,
            "{joint}: rms tau_l {}",
            self.rms_tau_l_nm
        );
    }

    /// `None` if the joint has no row from `from_tick` on.
    pub fn of(rows: &[&PlantRow], from_tick: u64) -> Option<Transparency> {
        let rows: Vec<&&PlantRow> = rows.iter().filter(|r| r.tick >= from_tick).collect();
        if rows.is_empty() {
            return None;
        }
        let max = |f: &dyn Fn(&PlantRow) -> f64| rows.iter().map(|r| f(r)).fold(0.0, f64::max);
        Some(Transparency {
            max_tau_l_nm: max(&|r| r.tau_l_nm.abs()),
            rms_tau_l_nm: (rows.iter().map(|r| r.tau_l_nm.powi(2)).sum::<f64>()
                / rows.len() as f64)
                .sqrt(),
            max_tau_g_nm: max(&|r| r.tau_g_nm.abs()),
            max_tracking_error_nm: max(&|r| (r.tau_s_true_nm - r.tau_g_nm).abs()),
        })
    }
}

impl std::fmt::Display for Transparency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "|tau_l| max {:.3} rms {:.3} Nm, |tau_g| max {:.2} Nm, |tau_s - tau_g| max {:.3} Nm",
            self.max_tau_l_nm, self.rms_tau_l_nm, self.max_tau_g_nm, self.max_tracking_error_nm
        )
    }
}
