//! The `launch` subcommand of exo-lab: the real processes of a scenario on this machine.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use protocol::agent_to_supervisor::JointState;
use protocol::keys::JointLeaf;
use protocol::status::supervisor::SupervisorStatus;
use protocol::{JointId, SystemConfig};
use rehabexos_tests::bench::TransportsOpened;
use rehabexos_tests::launch::{LaunchReport, LaunchSummaries, Tracking};
use rehabexos_tests::launch::{plant_summary_lines, supervisor_line};
use rehabexos_tests::procs::try_binary;
use sim_plant::{Scenario, ScenarioOptions};
use zenoh::Wait;
use zenoh_driver::session::{Role, ZenohArgs};

/// The plant's last ticks, whose supervisor reports are the shutdown's, not the run's.
const SHUTDOWN_TICKS: u64 = 10;

#[derive(Debug, clap::Args)]
pub struct LaunchArgs {
    /// Scenario the plant runs: fig7, fig8, rig-clamped, rig-free, rig-pulse, arm-hold,
    /// arm-sweep, arm-wall (the arm's agents wait for a supervisor's setpoints).
    pub name: String,
    /// Run length, s (default: the scenario's).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Control law of every agent.
    #[arg(long, default_value = "jtf1")]
    pub law: String,
    /// Control period, s.
    #[arg(long, default_value_t = 1e-3)]
    pub period: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Port of the plant's Zenoh endpoint on loopback (the hub every process connects to).
    #[arg(long, default_value_t = 7448)]
    pub hub_port: u16,
    /// Configuration file (default: the embedded one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seconds between live lines.
    #[arg(long, default_value_t = 1.0)]
    pub every: f64,
    /// Print the final summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Record the run into this MCAP file: every key (sensor samples, commands and the
    /// plant's truth at every tick; states every 4th sample), the arm's transforms and
    /// URDF, events. `exo-lab export FILE --csv DIR` turns it into CSV.
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Serve a Foxglove live view of the run on HOST:PORT (default 127.0.0.1:8765).
    #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = crate::foxglove_cmd::DEFAULT_VIEW)]
    pub view: Option<String>,
    /// Secure the run as a deployment is: certificates made on the spot (a CA and one
    /// per identity, in a temporary directory), every link TLS with mutual
    /// authentication and the access control of config/security/.
    #[arg(long)]
    pub secure: bool,
    /// Every agent whose joint has a `gain_schedule` table schedules its design over the
    /// supervisor's `M_ii(q)` (`joint-agent run --gain-schedule`).
    #[arg(long)]
    pub gain_schedule: bool,
    /// SCHED_FIFO at this priority for every process (their own `--rt-priority`).
    #[command(flatten)]
    pub realtime: zenoh_driver::realtime::RealtimeArgs,
}

/// The session flags of `launch --secure`: a deployment of the run on loopback, made
/// with its certificates in a temporary directory that goes with it.
struct Secured {
    deployment: zenoh_driver::deployment::Deployment,
    dir: PathBuf,
}

impl Secured {
    fn make(hub_port: u16) -> anyhow::Result<Secured> {
        let dir = std::env::temp_dir().join(format!("rehabexos-launch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let security = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security");
        let mut text = format!(
            "security_dir = {:?}\ncerts_dir = \"certs\"\n\n[[nodes]]\nname = \"local\"\n\
             address = \"127.0.0.1\"\n\n[[processes]]\nrun = \"plant\"\nnode = \"local\"\n\
             port = {hub_port}\n\n[[processes]]\nrun = \"supervisor\"\nnode = \"local\"\n\
             port = {}\n\n[[processes]]\nrun = \"monitor\"\nnode = \"local\"\n",
            security.to_string_lossy(),
            zenoh_driver::free_loopback_port()?
        );
        for joint in ["J1", "J2", "J3", "J4"] {
            text.push_str(&format!(
                "\n[[processes]]\nrun = \"agent\"\njoint = \"{joint}\"\nnode = \"local\"\nport = {}\n",
                zenoh_driver::free_loopback_port()?
            ));
        }
        let path = dir.join("deployment.toml");
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        let deployment = zenoh_driver::deployment::Deployment::load(&path)?;
        let made = rehabexos_tests::deploy::make_certs(
            &deployment,
            &deployment.certs_dir(),
            std::time::SystemTime::now(),
        )?;
        eprintln!(
            "[launch] secured: TLS with mutual authentication and the access control; \
             certificates for {} in {}",
            made.identities.join(", "),
            made.dir.display()
        );
        Ok(Secured { deployment, dir })
    }

    /// The session flags of `kind` (and `joint`): the role file, the CA, the identity
    /// and the endpoints, as the deployment gives them.
    fn session_flags(
        &self,
        kind: zenoh_driver::deployment::ProcessKind,
        joint: Option<&str>,
    ) -> anyhow::Result<Vec<String>> {
        let process = self.deployment.process("local", kind, joint)?;
        let session = [
            "--prefix",
            "-c",
            "--tls-ca",
            "--tls-cert",
            "--tls-key",
            "-l",
            "-e",
        ];
        let mut words = Vec::new();
        for (flag, value) in self.deployment.flags(process).pairs {
            if session.contains(&flag) {
                words.extend([flag.to_owned(), value]);
            }
        }
        Ok(words)
    }

    /// The monitor's session, for the launcher's own view of the run.
    fn monitor_args(&self) -> anyhow::Result<ZenohArgs> {
        let process = self.deployment.process(
            "local",
            zenoh_driver::deployment::ProcessKind::Monitor,
            None,
        )?;
        let certs = self.deployment.certs_dir();
        let identity = process.identity();
        Ok(ZenohArgs {
            zenoh_config: Some(self.deployment.security_dir().join("monitor.json5")),
            tls_ca: Some(certs.join("ca.pem")),
            tls_cert: Some(certs.join(format!("{identity}.pem"))),
            tls_key: Some(certs.join(format!("{identity}.key"))),
            connect: self.deployment.hub_endpoint().into_iter().collect(),
            ..ZenohArgs::default()
        })
    }
}

impl Drop for Secured {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

pub(crate) struct Running {
    pub(crate) name: String,
    pub(crate) child: Child,
    pub(crate) last_err: Arc<Mutex<String>>,
    pub(crate) stdout: Arc<Mutex<String>>,
    /// When the first stderr line starting with the marker given to [`spawn_marked`]
    /// was read.
    pub(crate) marked_at: Arc<Mutex<Option<Instant>>>,
    /// Unicast transports the child's zenoh logged as opened, and how many of them in
    /// low-latency mode (seen only with `RUST_LOG=zenoh_transport::unicast::manager=debug`:
    /// zenoh says nowhere else which mode a transport opened in).
    pub(crate) transports: Arc<Mutex<TransportsOpened>>,
}

/// The `RUST_LOG` filter under which zenoh logs each transport it opens with its mode.
pub(crate) const TRANSPORT_LOG_FILTER: &str = "zenoh_transport::unicast::manager=debug";

/// Starts a child whose stdout is kept and whose stderr is shown line by line, tagged
/// with its name (`quiet`: only its last line is kept, for the failure message).
pub(crate) fn spawn(name: &str, cmd: Command, quiet: bool) -> anyhow::Result<Running> {
    spawn_marked(name, cmd, quiet, None)
}

/// [`spawn`], also noting when the child first prints a stderr line starting with
/// `marker` (an announcement the caller times itself by, independent of Zenoh).
pub(crate) fn spawn_marked(
    name: &str,
    mut cmd: Command,
    quiet: bool,
    marker: Option<&'static str>,
) -> anyhow::Result<Running> {
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().with_context(|| format!("starting {name}"))?;
    let last_err = Arc::new(Mutex::new(String::new()));
    let stdout = Arc::new(Mutex::new(String::new()));
    let marked_at = Arc::new(Mutex::new(None));
    let transports = Arc::new(Mutex::new(TransportsOpened::default()));
    if let Some(err) = child.stderr.take() {
        let last = Arc::clone(&last_err);
        let marked = Arc::clone(&marked_at);
        let opened = Arc::clone(&transports);
        let tag = name.to_owned();
        std::thread::Builder::new()
            .name(format!("{name}-stderr"))
            .spawn(move || {
                for line in BufReader::new(err).lines().map_while(Result::ok) {
                    let now = Instant::now();
                    if !quiet {
                        eprintln!("[{tag}] {line}");
                    }
                    if marker.is_some_and(|m| line.starts_with(m))
                        && let Ok(mut at) = marked.lock()
                    {
                        at.get_or_insert(now);
                    }
                    if line.contains("New transport opened between")
                        && let Ok(mut t) = opened.lock()
                    {
                        t.opened += 1;
                        t.lowlatency += u64::from(line.contains("lowlatency: true"));
                    }
                    if let Ok(mut l) = last.lock() {
                        *l = line;
                    }
                }
            })
            .context("starting a reader thread")?;
    }
    if let Some(mut out) = child.stdout.take() {
        let sink = Arc::clone(&stdout);
        std::thread::Builder::new()
            .name(format!("{name}-stdout"))
            .spawn(move || {
                let mut text = String::new();
                let _ = out.read_to_string(&mut text);
                if let Ok(mut s) = sink.lock() {
                    *s = text;
                }
            })
            .context("starting a reader thread")?;
    }
    if !quiet {
        eprintln!("[launch] started {name} (pid {})", child.id());
    }
    Ok(Running {
        name: name.to_owned(),
        child,
        last_err,
        stdout,
        marked_at,
        transports,
    })
}

/// Asks a child to stop cleanly (SIGTERM), as Ctrl-C would.
pub(crate) fn terminate(p: &mut Running) {
    if matches!(p.child.try_wait(), Ok(None)) {
        let _ = Command::new("kill")
            .args(["-TERM", &p.child.id().to_string()])
            .status();
    }
}

pub(crate) fn wait_all(procs: &mut [Running], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    for p in procs.iter_mut() {
        loop {
            match p.child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                _ => {
                    eprintln!("[launch] {} did not stop in time: killed", p.name);
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    break;
                }
            }
        }
    }
}

/// `line` (a process's last JSON line) read as its summary document `T`; `None`, said
/// on stderr, when it does not read.
fn read_summary<T: serde::de::DeserializeOwned>(name: &str, line: Option<&str>) -> Option<T> {
    serde_json::from_str(line?)
        .map_err(|e| eprintln!("[summary] {name}: no summary to read ({e})"))
        .ok()
}

pub fn launch(args: &LaunchArgs) -> anyhow::Result<()> {
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let scenario = Scenario::build(
        &args.name,
        &config,
        &ScenarioOptions {
            seed: args.seed,
            ..ScenarioOptions::default()
        },
    )?;
    let duration_s = args.duration.unwrap_or(scenario.duration_s);
    protocol::validate::positive("--duration", duration_s)?;
    let joints: Vec<JointId> = scenario
        .joints
        .iter()
        .map(|j| j.parse::<JointId>())
        .collect::<Result<_, _>>()
        .context("scenario joint names")?;
    let secured = if args.secure {
        Some(Secured::make(args.hub_port)?)
    } else {
        None
    };
    let hub = match &secured {
        Some(s) => s.deployment.hub_endpoint().unwrap_or_default(),
        None => format!("tcp/127.0.0.1:{}", args.hub_port),
    };
    use zenoh_driver::deployment::ProcessKind;
    let session_args = |kind: ProcessKind, joint: Option<&str>| -> anyhow::Result<Vec<String>> {
        match &secured {
            Some(s) => s.session_flags(kind, joint),
            None if kind == ProcessKind::Plant => Ok(vec![String::from("-l"), hub.clone()]),
            None => Ok(vec![String::from("-e"), hub.clone()]),
        }
    };
    eprintln!(
        "[launch] scenario {} ({}), {} s, joints {}, hub {hub}",
        scenario.name,
        scenario.description,
        duration_s,
        scenario.joints.join(", ")
    );
    eprintln!("[launch] building the binaries if needed...");
    let plant_bin = try_binary("sim-plant").map_err(anyhow::Error::msg)?;
    let agent_bin = try_binary("joint-agent").map_err(anyhow::Error::msg)?;
    let supervised = scenario.controller.setpoint.is_none();
    let supervisor_bin = if supervised {
        Some(try_binary("supervisor").map_err(anyhow::Error::msg)?)
    } else {
        None
    };
    if let Some(path) = &args.record
        && path.extension().is_none_or(|e| e != "mcap")
    {
        bail!(
            "--record {}: give an .mcap file (for CSV: exo-lab export FILE.mcap --csv DIR)",
            path.display()
        );
    }
    if let Some(view) = &args.view {
        crate::foxglove_cmd::parse_listen(view)?;
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }

    let rt_args = args.realtime.child_args();
    let mut procs = Vec::new();
    let mut plant = Command::new(&plant_bin);
    plant.args([
        "run",
        "--scenario",
        &args.name,
        "--timing",
        "realtime",
        "--summary",
    ]);
    plant.args([
        "--seed",
        &args.seed.to_string(),
        "--period",
        &args.period.to_string(),
    ]);
    plant.args(["--duration", &duration_s.to_string()]);
    plant.args(session_args(ProcessKind::Plant, None)?);
    if let Some(c) = &args.config {
        plant.arg("--config").arg(c);
    }
    plant.args(&rt_args);
    procs.push(spawn("sim-plant", plant, false)?);
    // The launcher's own session is a member of the mesh: it joins before the other
    // members start, as they join before the plant's first tick. A member joining a
    // running loop makes every process set up a link and take its declarations at once,
    // which starves the loop (secured, the arm stopped in 7 of 12 starts that way, 3 of
    // 12 with this order: docs/findings.md).
    let zargs = match &secured {
        Some(s) => s.monitor_args()?,
        None => ZenohArgs {
            connect: vec![hub.clone()],
            ..ZenohArgs::default()
        },
    };
    let keys = zargs.keys()?;
    let session = zargs
        .open(Role::Member)
        .context("opening the launcher's zenoh session")?;
    wait_for_link(&session, &hub, Duration::from_secs(20))?;
    let bridge = BridgeChild(if args.record.is_some() || args.view.is_some() {
        let monitor = match &secured {
            Some(s) => s.session_flags(ProcessKind::Monitor, None)?,
            None => vec![String::from("-e"), hub.clone()],
        };
        Some(start_bridge(args, &monitor, args.view.as_deref())?)
    } else {
        None
    });
    if let Some(bin) = &supervisor_bin {
        let mut supervisor = Command::new(bin);
        supervisor.args(["run", "--timing", "realtime", "--summary"]);
        supervisor.args(["--plant-period", &args.period.to_string()]);
        supervisor.args(["--duration", &(duration_s + 15.0).to_string()]);
        supervisor.args(session_args(ProcessKind::Supervisor, None)?);
        if let Some(c) = &args.config {
            supervisor.arg("--config").arg(c);
        }
        supervisor.args(&rt_args);
        procs.push(spawn("supervisor", supervisor, false)?);
    }
    for j in &joints {
        let mut agent = Command::new(&agent_bin);
        agent.args([
            "run",
            "--joint",
            &j.to_string(),
            "--timing",
            "realtime",
            "--summary",
        ]);
        agent.args(["--law", &args.law, "--period", &args.period.to_string()]);
        if let Some(setpoint) = scenario.controller.setpoint {
            agent.args(["--setpoint", setpoint]);
        }
        let has_friction = config
            .joint_actuator(&j.to_string())
            .is_ok_and(|a| a.friction.is_some());
        if scenario.controller.friction_model && has_friction {
            agent.arg("--friction-model");
        }
        if let Some(jl) = scenario.controller.design_jl_kg_m2 {
            agent.args(["--jl", &jl.to_string()]);
        }
        let has_schedule = config
            .joints
            .get(&j.to_string())
            .is_some_and(|c| c.gain_schedule.is_some());
        if args.gain_schedule && has_schedule {
            agent.arg("--gain-schedule");
        }
        // The agents outlive the plant a little, so the plant ends the run.
        agent.args(["--duration", &(duration_s + 15.0).to_string()]);
        agent.args(session_args(ProcessKind::Agent, Some(&j.to_string()))?);
        if let Some(c) = &args.config {
            agent.arg("--config").arg(c);
        }
        agent.args(&rt_args);
        procs.push(spawn(&j.to_string(), agent, false)?);
    }

    let states = session
        .declare_subscriber(keys.every_joint(JointLeaf::State))
        .with(zenoh::handlers::FifoChannel::new(4096))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to joint states: {e}"))?;
    let supervisor_status = session
        .declare_subscriber(keys.supervisor_status())
        .with(zenoh::handlers::FifoChannel::new(16))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to the supervisor status: {e}"))?;
    let mut last_supervisor: Option<SupervisorStatus> = None;
    // The plant ends the run: from its last ticks on the supervisor reports the shutdown
    // (the plant's token gone, then the agents'), not the run.
    let end_tick = (duration_s / args.period).round() as u64;
    let shutdown_from = end_tick.saturating_sub(SHUTDOWN_TICKS);
    let shutdown_from_s = shutdown_from as f64 * args.period;
    let mut during_run: Option<SupervisorStatus> = None;
    let mut tracking = Tracking::new(args.period, 2.0_f64.min(duration_s / 2.0), &joints);
    let mut next_line = Instant::now() + Duration::from_secs_f64(args.every);
    let start = Instant::now();
    let hard_limit = Duration::from_secs_f64(duration_s + 60.0);
    let mut failure: Option<String> = None;
    loop {
        let mut first = states
            .recv_timeout(Duration::from_millis(50))
            .ok()
            .flatten();
        while let Some(sample) = first.take().or_else(|| states.try_recv().ok().flatten()) {
            let bytes = sample.payload().to_bytes();
            if let Ok(state) = protocol::wire::decode::<JointState>(&bytes) {
                tracking.add(&state);
            }
        }
        while let Ok(Some(sample)) = supervisor_status.try_recv() {
            if let Ok(status) =
                serde_json::from_slice::<SupervisorStatus>(&sample.payload().to_bytes())
            {
                if status.time_s < shutdown_from_s {
                    during_run = Some(status.clone());
                }
                last_supervisor = Some(status);
            }
        }
        if Instant::now() >= next_line {
            next_line += Duration::from_secs_f64(args.every);
            for line in tracking.lines() {
                eprintln!("[live] {line}");
            }
            if let Some(status) = &last_supervisor {
                eprintln!("[live] {}", supervisor_line(status));
            }
        }
        if stop.load(Ordering::Relaxed) {
            eprintln!("[launch] Ctrl-C: stopping every process");
            break;
        }
        // The plant ending is the normal end; any other exit first is a failure.
        let mut plant_done = false;
        for p in procs.iter_mut() {
            if let Ok(Some(status)) = p.child.try_wait() {
                if p.name == "sim-plant" && status.success() {
                    plant_done = true;
                } else if !status.success() || p.name != "sim-plant" {
                    let last = p.last_err.lock().map(|l| l.clone()).unwrap_or_default();
                    failure = Some(format!("{} exited early ({status}): {last}", p.name));
                }
            }
        }
        if failure.is_some() || plant_done || start.elapsed() > hard_limit {
            break;
        }
    }
    // Drain what is still queued, then stop everyone cleanly.
    while let Ok(Some(sample)) = states.try_recv() {
        if let Ok(state) = protocol::wire::decode::<JointState>(&sample.payload().to_bytes()) {
            tracking.add(&state);
        }
    }
    for p in procs.iter_mut() {
        terminate(p);
    }
    wait_all(&mut procs, Duration::from_secs(10));
    // Give the reader threads a moment to collect the summaries.
    std::thread::sleep(Duration::from_millis(200));
    drop(states);
    let _ = session.close().wait();
    // The recorder last: what the processes sent until they stopped is in.
    drop(bridge);

    let mut summaries = LaunchSummaries::default();
    for p in &procs {
        let text = p.stdout.lock().map(|s| s.clone()).unwrap_or_default();
        // The last JSON line, read as the process's document; one that does not read is
        // said and left out (`null`), as a process that printed none.
        let line = text
            .lines()
            .rev()
            .find(|l| serde_json::from_str::<serde::de::IgnoredAny>(l).is_ok());
        match p.name.as_str() {
            "sim-plant" => summaries.plant = read_summary(&p.name, line),
            "supervisor" => summaries.supervisor = read_summary(&p.name, line),
            joint => {
                summaries
                    .agents
                    .insert(joint.to_owned(), read_summary(&p.name, line));
            }
        }
    }
    eprintln!(
        "[launch] summary (errors after {:.1} s, outside faults):",
        tracking.warmup_s
    );
    for (name, t) in &tracking.joints {
        eprintln!(
            "[summary] {name}: {} state reports, max |e| {:.3} Nm, rms e {} Nm, peak tau_m {:.1} Nm, faults [{}], jitter p99 {:.0} us, late {}, missed {}",
            t.reports,
            t.max_abs_error_nm,
            rehabexos_tests::launch::figure(t.rms_error_nm(), 0, 3),
            t.peak_motor_torque_nm,
            t.faults_seen.join(","),
            t.worst_jitter_p99_us,
            t.late,
            t.missed
        );
    }
    if let Some(plant) = &summaries.plant {
        for line in plant_summary_lines(plant) {
            eprintln!("[summary] {line}");
        }
    }
    if let Some(status) = &during_run {
        eprintln!("[summary] during the run: {}", supervisor_line(status));
    }
    if let Some(sup) = &summaries.supervisor {
        let mut shutdown = 0;
        for d in &sup.detections {
            if d.tick >= shutdown_from {
                shutdown += 1;
            } else {
                eprintln!(
                    "[summary] supervisor detection during the run: {}",
                    serde_json::to_string(d).unwrap_or_default()
                );
            }
        }
        if shutdown > 0 {
            eprintln!(
                "[summary] supervisor: {shutdown} detection(s) at the end of the run (the plant stopped, then the agents), as expected"
            );
        }
    }
    if args.json {
        let report = LaunchReport {
            scenario: args.name.clone(),
            duration_s,
            tracking,
            summaries,
            failure: failure.clone(),
        };
        // Through a value: keys sorted at every level, as the `json!` report was.
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::to_value(&report)?)?
        );
    }
    if let Some(f) = failure {
        bail!("{f}");
    }
    Ok(())
}

/// The recorder (or live view) child of a launch: asked to stop, and waited for, however
/// the launch ends, so its file is closed and its port freed.
struct BridgeChild(Option<Running>);

impl Drop for BridgeChild {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            terminate(&mut child);
            wait_all(std::slice::from_mut(&mut child), Duration::from_secs(30));
        }
    }
}

/// Starts the recorder (or the live view) as a child `exo-lab record` (`view`), a client
/// of the plant's hub at a lower priority, once the hub listens; waits until it is
/// subscribed, so that it sees the run from its first tick.
/// The bridge's session flags are `session` (`-e HUB`, or a secured run's monitor flags).
fn start_bridge(
    args: &LaunchArgs,
    session: &[String],
    listen: Option<&str>,
) -> anyhow::Result<Running> {
    let addr = format!("127.0.0.1:{}", args.hub_port);
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(&addr).is_err() {
        if Instant::now() > deadline {
            bail!("the plant's hub {addr} did not open within 20 s: cannot record");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let exe = try_binary("exo-lab").map_err(anyhow::Error::msg)?;
    let mut cmd = Command::new(exe);
    let (name, marker) = match &args.record {
        Some(path) => {
            cmd.arg("record").arg("--out").arg(path);
            // The launcher stops it once every process has stopped.
            cmd.args(["--idle", "1e9"]);
            if let Some(l) = listen {
                cmd.args(["--view", l]);
            }
            ("recorder", "[record] subscribed")
        }
        None => {
            cmd.args([
                "view",
                "--listen",
                listen.unwrap_or(crate::foxglove_cmd::DEFAULT_VIEW),
            ]);
            ("view", "[view] subscribed")
        }
    };
    cmd.args(session);
    if args.record.is_some() {
        // A peer of the mesh, not a client of the plant: what the agents send after the
        // plant has stopped still reaches it. At the processes' own priority: a record
        // the run asked for falls behind (and the plant drops samples to it) if it is
        // starved whenever the machine is busy.
        cmd.args(["--mode", "peer", "--nice", "0"]);
    }
    if let Some(c) = &args.config {
        cmd.arg("--config").arg(c);
    }
    for (key, value) in [
        ("scenario", args.name.clone()),
        ("law", args.law.clone()),
        ("seed", args.seed.to_string()),
        ("period_s", args.period.to_string()),
    ] {
        cmd.arg("--meta").arg(format!("launch.{key}={value}"));
    }
    let mut child = spawn_marked(name, cmd, false, Some(marker))?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while child.marked_at.lock().map(|m| m.is_none()).unwrap_or(true) {
        if let Ok(Some(status)) = child.child.try_wait() {
            let last = child.last_err.lock().map(|l| l.clone()).unwrap_or_default();
            bail!("the {name} stopped before it subscribed ({status}): {last}");
        }
        if Instant::now() > deadline {
            terminate(&mut child);
            bail!("the {name} did not subscribe within 30 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(child)
}

/// Waits until `session` is linked to another session (the plant, the only one running),
/// at most `timeout`.
fn wait_for_link(session: &zenoh::Session, hub: &str, timeout: Duration) -> anyhow::Result<()> {
    let give_up = Instant::now() + timeout;
    while session.info().peers_zid().wait().next().is_none() {
        if Instant::now() >= give_up {
            anyhow::bail!("the launcher's session found no plant at {hub} within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}
