//! The topology floor of `exo-lab bench-loop`: the loop's own shape in raw UDP on
//! loopback. This process is the plant-like side: every period, at a deadline counted
//! from the start, it sends one sensor datagram to each of N agent-like echoes (child
//! `exo-lab udp-agent`); a receive thread stamps their replies as they arrive, and the
//! pacing thread takes them at the next deadline, as the plant does; a
//! supervisor-like child (`exo-lab udp-supervisor`) sends setpoints to every echo at its
//! own rate and receives the states they send every few sensors. Datagrams have the
//! encoded sizes of the real messages. `exo-lab topology-floor` runs it alone.
//!
//! The pure parts (datagram format, the tally of replies, the documents) are in
//! [`rehabexos_tests::floor`].

use std::net::{SocketAddr, UdpSocket};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, anyhow, bail};
use rehabexos_tests::floor::{
    AgentEcho, AgentEvent, AgentFloorReport, Datagram, FloorInputs, Kind, MAX_DATAGRAM_BYTES,
    ReplyTally, SetpointCounts, SupervisorEcho, SupervisorEvent, SupervisorFloorReport,
    TopologyBytes, TopologyFloor, next_round, parse_taskset_list, topology_payload_bytes,
};
use zenoh_driver::spin::SpinMargin;

use crate::bench_cmd::{child_command, parse_env};
use crate::launch_cmd::{Running, spawn, wait_all};

/// The plant's default spin bound (sim-plant `--spin-max-us`), as `bench-loop`'s floor.
const PACING_SPIN_MAX_NS: u64 = 200_000;

/// Unmeasured ticks after every echo answered once (sockets up, caches warm).
const WARMUP: Duration = Duration::from_millis(500);

/// The longest wait for every echo's first reply (the processes starting).
const CONNECT_TIMEOUT: Duration = Duration::from_secs(15);

/// How long after the last deadline the last replies are still taken.
const DRAIN: Duration = Duration::from_millis(200);

/// The children's `--timeout-s` backstop beyond the longest run they can be part of.
const CHILD_TIMEOUT_MARGIN_S: f64 = 30.0;

/// Stop datagrams sent to each child (loopback rarely drops one; the timeout is the
/// backstop).
const STOP_REPEATS: usize = 3;

/// The longest wait for the children to exit after the stop, before they are killed.
const REAP_TIMEOUT: Duration = Duration::from_secs(5);

/// The longest wait for a child's document once it exited (its stdout reader thread).
const DOCUMENT_WAIT: Duration = Duration::from_secs(2);

/// How long a blocking receive waits before it looks at its timeout or stop flag again.
const RECV_POLL: Duration = Duration::from_millis(100);

/// Warm-up ticks between two looks at whether a child has died.
const CHILD_CHECK_TICKS: u64 = 100;

/// What [`topology_floor`] runs.
#[derive(Debug, Clone)]
pub struct FloorSpec {
    /// Agent-like echoes, 1 ..= 32.
    pub joints: usize,
    pub period: Duration,
    /// Measured ticks (after the warm-up).
    pub ticks: u64,
    /// Rate of the supervisor-like process; `None`: no supervisor-like process.
    pub supervisor_hz: Option<f64>,
    /// An echo sends a state after every `state_every`-th sensor.
    pub state_every: u32,
    /// CPUs of the plant-like side (this thread, for the run, and its receive thread),
    /// taskset list.
    pub plant_cpus: Option<String>,
    /// CPUs of the echoes and the supervisor-like process, taskset list.
    pub agent_cpus: Option<String>,
    /// Extra environment of every child.
    pub env: Vec<(String, String)>,
    /// Do not show the children's stderr.
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct TopologyFloorArgs {
    /// Agent-like echoes, 1 ..= 32.
    #[arg(long, default_value_t = 4)]
    pub joints: usize,
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Measured length, s (after a warm-up).
    #[arg(long, default_value_t = 1.0)]
    pub duration: f64,
    /// Rate of the supervisor-like process's setpoints, Hz.
    #[arg(long, default_value_t = 250.0)]
    pub supervisor_hz: f64,
    /// No supervisor-like process (no setpoints, no states).
    #[arg(long)]
    pub no_supervisor: bool,
    /// An echo sends a state after every this many sensors.
    #[arg(long, default_value_t = 4)]
    pub state_every: u32,
    /// CPUs for the plant-like side (this process's measuring thread), taskset list.
    #[arg(long, value_name = "LIST")]
    pub plant_cpus: Option<String>,
    /// CPUs for the echoes and the supervisor-like process, taskset list.
    #[arg(long, value_name = "LIST")]
    pub agent_cpus: Option<String>,
    /// Extra environment for every child process, KEY=VALUE (repeatable).
    #[arg(long = "env", value_name = "KEY=VALUE")]
    pub env: Vec<String>,
    /// Print the result as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Let every child print its stderr here.
    #[arg(long)]
    pub verbose: bool,
}

#[derive(Debug, clap::Args)]
pub struct UdpAgentArgs {
    /// Address to bind, e.g. 127.0.0.1:40000.
    #[arg(long)]
    pub bind: String,
    /// Joint index, 0-based.
    #[arg(long)]
    pub joint: u16,
    /// Bytes of each command datagram.
    #[arg(long)]
    pub command_bytes: usize,
    /// Bytes of each state datagram.
    #[arg(long)]
    pub state_bytes: usize,
    /// A state after every this many sensors.
    #[arg(long, default_value_t = 4)]
    pub state_every: u32,
    /// Address of the supervisor-like process (none: no states).
    #[arg(long)]
    pub supervisor: Option<String>,
    /// Exit after this long even without a stop datagram, s.
    #[arg(long, default_value_t = 120.0)]
    pub timeout_s: f64,
}

#[derive(Debug, clap::Args)]
pub struct UdpSupervisorArgs {
    /// Address to bind, e.g. 127.0.0.1:40001.
    #[arg(long)]
    pub bind: String,
    /// The agent-like echoes' addresses, in joint order (comma-separated).
    #[arg(long, value_delimiter = ',', required = true)]
    pub agents: Vec<String>,
    /// Setpoint rate, Hz.
    #[arg(long, default_value_t = 250.0)]
    pub rate_hz: f64,
    /// Bytes of each setpoint datagram.
    #[arg(long)]
    pub setpoint_bytes: usize,
    /// Exit after this long even without a stop datagram, s.
    #[arg(long, default_value_t = 120.0)]
    pub timeout_s: f64,
}

/// UNIX time, ns: the clock the processes on one machine share.
fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn ns_since(origin: Instant, at: Instant) -> u64 {
    u64::try_from(at.saturating_duration_since(origin).as_nanos()).unwrap_or(u64::MAX)
}

/// A receive that found nothing: a timeout, or (before a peer binds) loopback's
/// "connection refused".
fn nothing_received(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::ConnectionRefused
    )
}

fn check_size(what: &str, bytes: usize) -> anyhow::Result<()> {
    if bytes > MAX_DATAGRAM_BYTES {
        bail!("{what} {bytes}: at most {MAX_DATAGRAM_BYTES} bytes");
    }
    Ok(())
}

/// `exo-lab udp-agent`: the agent-like echo. Answers each sensor datagram with a command
/// to its sender at once, sends a state to the supervisor-like process every few sensors,
/// counts and times the setpoints; at a stop datagram or the timeout prints its
/// [`AgentFloorReport`] as one JSON line.
pub fn udp_agent(args: &UdpAgentArgs) -> anyhow::Result<()> {
    protocol::validate::positive("--timeout-s", args.timeout_s)?;
    check_size("--command-bytes", args.command_bytes)?;
    check_size("--state-bytes", args.state_bytes)?;
    let supervisor: Option<SocketAddr> = args
        .supervisor
        .as_deref()
        .map(|a| a.parse().with_context(|| format!("--supervisor {a}")))
        .transpose()?;
    let socket = UdpSocket::bind(&args.bind).with_context(|| format!("binding {}", args.bind))?;
    socket
        .set_read_timeout(Some(RECV_POLL))
        .context("setting the read timeout")?;
    let mut echo = AgentEcho::new(
        args.joint,
        args.state_every,
        supervisor.is_some(),
        std::process::id(),
    );
    let end = Instant::now() + Duration::from_secs_f64(args.timeout_s);
    let mut buf = [0u8; MAX_DATAGRAM_BYTES];
    let mut out = [0u8; MAX_DATAGRAM_BYTES];
    while Instant::now() < end {
        let (len, from) = match socket.recv_from(&mut buf) {
            Ok(r) => r,
            Err(e) if nothing_received(&e) => continue,
            Err(e) => return Err(e).context("receiving"),
        };
        match echo.on_datagram(&buf[..len], unix_now_ns()) {
            AgentEvent::Answer { command, state } => {
                let n = command.write(args.command_bytes, &mut out)?;
                if socket.send_to(&out[..n], from).is_err() {
                    echo.note_send_failure();
                }
                if let (Some(state), Some(to)) = (state, supervisor) {
                    let state = Datagram {
                        stamp_ns: unix_now_ns(),
                        ..state
                    };
                    let n = state.write(args.state_bytes, &mut out)?;
                    if socket.send_to(&out[..n], to).is_err() {
                        echo.note_send_failure();
                    }
                }
            }
            AgentEvent::Stop => break,
            AgentEvent::Setpoint | AgentEvent::Rejected => {}
        }
    }
    println!("{}", serde_json::to_string(&echo.report())?);
    Ok(())
}

/// `exo-lab udp-supervisor`: the supervisor-like process. A thread sends a setpoint to
/// every agent-like echo at `--rate-hz`, at deadlines counted from its start (sleeping,
/// as the supervisor does not spin); the main thread receives and times their states; at
/// a stop datagram or the timeout it prints its [`SupervisorFloorReport`] as one JSON
/// line.
pub fn udp_supervisor(args: &UdpSupervisorArgs) -> anyhow::Result<()> {
    protocol::validate::positive("--timeout-s", args.timeout_s)?;
    let rate_hz = protocol::validate::positive("--rate-hz", args.rate_hz)?;
    check_size("--setpoint-bytes", args.setpoint_bytes)?;
    let agents: Vec<SocketAddr> = args
        .agents
        .iter()
        .map(|a| a.parse().with_context(|| format!("--agents: {a}")))
        .collect::<anyhow::Result<_>>()?;
    let period_ns = ((1e9 / rate_hz).round() as u64).max(1);
    let socket = UdpSocket::bind(&args.bind).with_context(|| format!("binding {}", args.bind))?;
    socket
        .set_read_timeout(Some(RECV_POLL))
        .context("setting the read timeout")?;
    let sender_socket = socket.try_clone().context("cloning the socket")?;
    let end = Instant::now() + Duration::from_secs_f64(args.timeout_s);
    let stop = Arc::new(AtomicBool::new(false));
    let sender = {
        let stop = Arc::clone(&stop);
        let agents = agents.clone();
        let setpoint_bytes = args.setpoint_bytes;
        std::thread::Builder::new()
            .name("setpoints".to_owned())
            .spawn(move || {
                send_setpoints(
                    &sender_socket,
                    &agents,
                    setpoint_bytes,
                    period_ns,
                    end,
                    &stop,
                )
            })
            .context("starting the setpoint thread")?
    };
    let mut sup = SupervisorEcho::new(agents.len(), std::process::id());
    let mut buf = [0u8; MAX_DATAGRAM_BYTES];
    let mut failure = None;
    while Instant::now() < end && !sender.is_finished() {
        match socket.recv(&mut buf) {
            Ok(len) => {
                if sup.on_datagram(&buf[..len], unix_now_ns()) == SupervisorEvent::Stop {
                    break;
                }
            }
            Err(e) if nothing_received(&e) => {}
            Err(e) => {
                failure = Some(anyhow::Error::new(e).context("receiving"));
                break;
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    // The sender sleeps at most a period and looks at the flag before each round.
    let sent = sender
        .join()
        .map_err(|_| anyhow!("the setpoint thread panicked"))??;
    if let Some(e) = failure {
        return Err(e);
    }
    println!("{}", serde_json::to_string(&sup.report(sent))?);
    Ok(())
}

/// The supervisor-like process's setpoints, until `stop` or `end`.
fn send_setpoints(
    socket: &UdpSocket,
    agents: &[SocketAddr],
    setpoint_bytes: usize,
    period_ns: u64,
    end: Instant,
    stop: &AtomicBool,
) -> anyhow::Result<SetpointCounts> {
    let mut counts = SetpointCounts::default();
    let mut out = [0u8; MAX_DATAGRAM_BYTES];
    let origin = Instant::now();
    let mut round: u64 = 0;
    while !stop.load(Ordering::Relaxed) {
        let deadline = origin + Duration::from_nanos(period_ns.saturating_mul(round));
        if deadline >= end {
            break;
        }
        if let Some(wait) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        for (joint, to) in (0u16..).zip(agents) {
            let d = Datagram::new(Kind::Setpoint, joint, round, unix_now_ns());
            let n = d.write(setpoint_bytes, &mut out)?;
            counts.setpoints += 1;
            if socket.send_to(&out[..n], to).is_err() {
                counts.send_failures += 1;
            }
        }
        let (next, skipped) = next_round(round, ns_since(origin, Instant::now()), period_ns);
        round = next;
        counts.skipped_deadlines += skipped;
    }
    Ok(counts)
}

/// `exo-lab topology-floor`: the floor alone, its summary on stderr (`--json`: the
/// [`TopologyFloor`] on stdout).
pub fn topology_floor_cmd(args: &TopologyFloorArgs) -> anyhow::Result<()> {
    let rate = protocol::validate::positive("--rate", args.rate)?;
    let duration_s = protocol::validate::positive("--duration", args.duration)?;
    let spec = FloorSpec {
        joints: args.joints,
        period: Duration::from_secs_f64(1.0 / rate),
        ticks: ((duration_s * rate).round() as u64).max(1),
        supervisor_hz: (!args.no_supervisor).then_some(args.supervisor_hz),
        state_every: args.state_every,
        plant_cpus: args.plant_cpus.clone(),
        agent_cpus: args.agent_cpus.clone(),
        env: parse_env(&args.env)?,
        quiet: !args.verbose,
    };
    let floor = topology_floor(&spec)?;
    for line in floor.lines() {
        eprintln!("[floor] {line}");
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&floor)?);
    }
    Ok(())
}

/// A free UDP address on loopback, below the ephemeral range (see
/// [`zenoh_driver::free_loopback_port`]) and not one of `taken`.
fn free_udp_addr(taken: &mut Vec<u16>) -> anyhow::Result<SocketAddr> {
    for _ in 0..64 {
        let port = zenoh_driver::free_loopback_port().context("finding a free port")?;
        if !taken.contains(&port) && UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            taken.push(port);
            return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
        }
    }
    bail!("no free UDP port on loopback after 64 tries")
}

/// The calling thread pinned to a CPU list for as long as this lives; its previous list
/// is restored on drop (a caller such as `bench-loop` goes on with its own pinning).
struct ThreadPin {
    tid: String,
    previous: String,
}

fn set_thread_cpus(tid: &str, list: &str) -> anyhow::Result<()> {
    let status = Command::new("taskset")
        .args(["-p", "-c", list, tid])
        .stdout(Stdio::null())
        .status()
        .context("running taskset")?;
    if !status.success() {
        bail!("taskset -p -c {list} {tid} failed: {status}");
    }
    Ok(())
}

fn pin_this_thread(cpus: &str) -> anyhow::Result<ThreadPin> {
    let link = std::fs::read_link("/proc/thread-self").context("reading /proc/thread-self")?;
    let tid = link
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .ok_or_else(|| anyhow!("/proc/thread-self -> {}: no thread id", link.display()))?;
    let out = Command::new("taskset")
        .args(["-c", "-p", &tid])
        .output()
        .context("running taskset")?;
    let text = String::from_utf8_lossy(&out.stdout);
    let previous = parse_taskset_list(&text)
        .ok_or_else(|| anyhow!("taskset -c -p {tid}: unexpected answer {text:?}"))?
        .to_owned();
    set_thread_cpus(&tid, cpus)?;
    Ok(ThreadPin { tid, previous })
}

impl Drop for ThreadPin {
    fn drop(&mut self) {
        if let Err(e) = set_thread_cpus(&self.tid, &self.previous) {
            eprintln!("[floor] restoring this thread's CPUs: {e:#}");
        }
    }
}

/// What the plant-like side's receive thread read.
#[derive(Debug, Clone, Copy)]
enum Received {
    /// A floor datagram and the instant it was read.
    Datagram(Datagram, Instant),
    Rejected,
    Failed(std::io::ErrorKind),
}

/// Replies queued between the receive thread and the pacing thread (the pacing thread
/// takes them at every deadline; a full queue makes the receive thread wait, the socket
/// buffering meanwhile).
const REPLY_QUEUE_DEPTH: usize = 16_384;

/// The plant-like side's receive thread: a blocking receive that stamps each datagram as
/// it is read and queues it, as the plant's Zenoh receive thread does; so a reply's
/// arrival never waits for the pacing thread, whose sleeps a socket timeout could not
/// make (Linux rounds `SO_RCVTIMEO` up to scheduler ticks: several ms).
fn start_receiver(
    socket: &UdpSocket,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<(Receiver<Received>, JoinHandle<()>)> {
    let socket = socket
        .try_clone()
        .context("cloning the plant-like socket")?;
    socket
        .set_read_timeout(Some(RECV_POLL))
        .context("setting the read timeout")?;
    let (tx, rx) = mpsc::sync_channel(REPLY_QUEUE_DEPTH);
    let handle = std::thread::Builder::new()
        .name("floor-receive".to_owned())
        .spawn(move || {
            let mut buf = [0u8; MAX_DATAGRAM_BYTES];
            while !stop.load(Ordering::Relaxed) {
                let received = match socket.recv(&mut buf) {
                    Ok(len) => {
                        let at = Instant::now();
                        match Datagram::parse(&buf[..len]) {
                            Ok(d) => Received::Datagram(d, at),
                            Err(_) => Received::Rejected,
                        }
                    }
                    Err(e) if nothing_received(&e) => continue,
                    Err(e) => Received::Failed(e.kind()),
                };
                let failed = matches!(received, Received::Failed(_));
                if tx.send(received).is_err() || failed {
                    return;
                }
            }
        })
        .context("starting the receive thread")?;
    Ok((rx, handle))
}

/// The plant-like side's sending socket, its send buffer and the queue of what the
/// receive thread read.
struct PlantLink<'a> {
    socket: &'a UdpSocket,
    replies: Receiver<Received>,
    send_buf: [u8; MAX_DATAGRAM_BYTES],
    send_failures: u64,
}

impl PlantLink<'_> {
    /// Writes `d` into the send buffer; returns its length.
    fn prepare(&mut self, d: Datagram, size_bytes: usize) -> anyhow::Result<usize> {
        Ok(d.write(size_bytes, &mut self.send_buf)?)
    }

    /// Sends the first `len` bytes of the send buffer; a failure is counted, not fatal.
    fn send_prepared(&mut self, len: usize, to: SocketAddr) {
        if self.socket.send_to(&self.send_buf[..len], to).is_err() {
            self.send_failures += 1;
        }
    }

    /// Everything the receive thread has queued, in order.
    fn drain(&mut self, mut on: impl FnMut(Received)) -> anyhow::Result<()> {
        loop {
            match self.replies.try_recv() {
                Ok(Received::Failed(kind)) => bail!("receiving replies: {kind}"),
                Ok(received) => on(received),
                Err(TryRecvError::Empty) => return Ok(()),
                Err(TryRecvError::Disconnected) => bail!("the receive thread ended"),
            }
        }
    }
}

/// Waits for `deadline` as the plant paces its ticks: sleeps until the spin margin
/// before it, then spins.
fn wait_until(spin: &mut SpinMargin, deadline: Instant) {
    let now = Instant::now();
    let Some(remaining) = deadline.checked_duration_since(now) else {
        return;
    };
    let margin = Duration::from_nanos(spin.margin_ns());
    if remaining > margin {
        let wake = now + (remaining - margin);
        std::thread::sleep(remaining - margin);
        let overshoot = Instant::now().saturating_duration_since(wake);
        spin.record_overshoot_ns(u64::try_from(overshoot.as_nanos()).unwrap_or(u64::MAX));
    }
    while Instant::now() < deadline {
        std::hint::spin_loop();
    }
}

fn check_children(procs: &mut [Running]) -> anyhow::Result<()> {
    for p in procs.iter_mut() {
        if let Ok(Some(status)) = p.child.try_wait() {
            let last = p.last_err.lock().map(|l| l.clone()).unwrap_or_default();
            bail!("{} exited early ({status}): {last}", p.name);
        }
    }
    Ok(())
}

/// Warm-up sensors every period until every echo answered once, then [`WARMUP`] more.
fn warm_up(
    link: &mut PlantLink<'_>,
    agents: &[SocketAddr],
    sensor_bytes: usize,
    period: Duration,
    procs: &mut [Running],
) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut answered = vec![false; agents.len()];
    let mut warm_until: Option<Instant> = None;
    for seq in 0u64.. {
        let now = Instant::now();
        if warm_until.is_some_and(|t| now >= t) {
            return Ok(());
        }
        if warm_until.is_none() && now - start > CONNECT_TIMEOUT {
            let silent: Vec<usize> = (0..agents.len()).filter(|&j| !answered[j]).collect();
            bail!("no reply within {CONNECT_TIMEOUT:?} from the echoes of joints {silent:?}");
        }
        if seq.is_multiple_of(CHILD_CHECK_TICKS) {
            check_children(procs)?;
        }
        for (joint, &to) in (0u16..).zip(agents) {
            let d = Datagram {
                warmup: true,
                ..Datagram::new(Kind::Sensor, joint, seq, ns_since(start, Instant::now()))
            };
            let len = link.prepare(d, sensor_bytes)?;
            link.send_prepared(len, to);
        }
        std::thread::sleep((now + period).saturating_duration_since(Instant::now()));
        link.drain(|received| {
            if let Received::Datagram(d, _) = received
                && d.kind == Kind::Command
                && d.warmup
                && let Some(a) = answered.get_mut(usize::from(d.joint))
            {
                *a = true;
            }
        })?;
        if warm_until.is_none() && answered.iter().all(|&a| a) {
            warm_until = Some(Instant::now() + WARMUP);
        }
    }
    Ok(())
}

/// What the plant-like side measured.
struct PlantOutcome {
    tally: ReplyTally,
    rejected: u64,
}

/// The measured ticks: at each deadline the replies queued so far, the late count, then
/// one sensor to every echo.
fn measure(
    link: &mut PlantLink<'_>,
    agents: &[SocketAddr],
    sizes: TopologyBytes,
    period: Duration,
    mut tally: ReplyTally,
    ticks: u64,
) -> anyhow::Result<PlantOutcome> {
    let period_ns = u64::try_from(period.as_nanos()).context("period too long")?;
    let mut spin = SpinMargin::with_max_ns(PACING_SPIN_MAX_NS);
    let mut rejected: u64 = 0;
    let origin = Instant::now();
    let mut take = |received: Received, tally: &mut ReplyTally| match received {
        // A warm-up reply coming late is neither measured nor stray.
        Received::Datagram(d, _) if d.kind == Kind::Command && d.warmup => {}
        Received::Datagram(d, at) if d.kind == Kind::Command => {
            tally.reply(usize::from(d.joint), d.seq, ns_since(origin, at));
        }
        _ => rejected += 1,
    };
    for tick in 0..=ticks {
        wait_until(
            &mut spin,
            origin + Duration::from_nanos(period_ns.saturating_mul(tick)),
        );
        link.drain(|r| take(r, &mut tally))?;
        tally.deadline(tick);
        if tick == ticks {
            break;
        }
        for (joint, &to) in (0u16..).zip(agents) {
            let d = Datagram::new(Kind::Sensor, joint, tick, ns_since(origin, Instant::now()));
            let len = link.prepare(d, sizes.sensor)?;
            let at = Instant::now();
            tally.sent(usize::from(joint), tick, ns_since(origin, at));
            link.send_prepared(len, to);
        }
    }
    // The last replies.
    std::thread::sleep(DRAIN);
    link.drain(|r| take(r, &mut tally))?;
    Ok(PlantOutcome { tally, rejected })
}

/// The last line of a child's stdout that reads as its document, waiting a little for
/// its reader thread once the child exited.
fn document<T: serde::de::DeserializeOwned>(p: &Running) -> Option<T> {
    let end = Instant::now() + DOCUMENT_WAIT;
    loop {
        let text = p.stdout.lock().map(|s| s.clone()).unwrap_or_default();
        if let Some(doc) = text
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<T>(l).ok())
        {
            return Some(doc);
        }
        if Instant::now() >= end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Runs the topology floor (module documentation): starts the supervisor-like process
/// and the N echoes, warms up, measures `spec.ticks` ticks on the calling thread, stops
/// and reaps every child and gathers their documents. Every child has exited when this
/// returns; one that did not exit cleanly, or printed no document, is an error.
pub fn topology_floor(spec: &FloorSpec) -> anyhow::Result<TopologyFloor> {
    if spec.period.is_zero() {
        bail!("the floor's period must be positive");
    }
    if spec.state_every == 0 {
        bail!("--state-every must be at least 1");
    }
    if let Some(hz) = spec.supervisor_hz {
        protocol::validate::positive("--supervisor-hz", hz)?;
    }
    let sizes = topology_payload_bytes()?;
    // Before any child starts: the tally is the run's one large allocation.
    let tally = ReplyTally::new(spec.joints, spec.ticks)?;
    let period_ns = u64::try_from(spec.period.as_nanos()).context("period too long")?;
    let exe = std::env::current_exe().context("finding exo-lab's own path")?;
    let run_s = spec.period.as_secs_f64() * spec.ticks as f64;
    let timeout_s =
        (CONNECT_TIMEOUT + WARMUP + DRAIN).as_secs_f64() + run_s + CHILD_TIMEOUT_MARGIN_S;
    let timeout_arg = timeout_s.to_string();
    let socket = UdpSocket::bind("127.0.0.1:0").context("binding the plant-like socket")?;
    let local = socket
        .local_addr()
        .context("the plant-like socket's address")?;
    let mut taken = Vec::new();
    let agents: Vec<SocketAddr> = (0..spec.joints)
        .map(|_| free_udp_addr(&mut taken))
        .collect::<anyhow::Result<_>>()?;
    let supervisor: Option<SocketAddr> = spec
        .supervisor_hz
        .map(|_| free_udp_addr(&mut taken))
        .transpose()?;
    let agent_cpus = spec.agent_cpus.as_deref();
    let mut procs: Vec<Running> = Vec::new();
    let stop_receiving = Arc::new(AtomicBool::new(false));
    let mut receiver: Option<JoinHandle<()>> = None;
    eprintln!(
        "[floor] topology floor: {} UDP echoes{}, {} ticks of {} us...",
        spec.joints,
        spec.supervisor_hz
            .map_or_else(String::new, |hz| format!(" and a supervisor at {hz} Hz")),
        spec.ticks,
        period_ns as f64 / 1e3
    );
    let run = (|| {
        if let (Some(addr), Some(hz)) = (supervisor, spec.supervisor_hz) {
            let list: Vec<String> = agents.iter().map(SocketAddr::to_string).collect();
            let mut cmd = child_command(&exe, agent_cpus, &spec.env);
            cmd.args(["udp-supervisor", "--bind", &addr.to_string()])
                .args(["--agents", &list.join(","), "--rate-hz", &hz.to_string()])
                .args(["--setpoint-bytes", &sizes.setpoint.to_string()])
                .args(["--timeout-s", &timeout_arg]);
            procs.push(spawn("udp-supervisor", cmd, spec.quiet)?);
        }
        for (joint, addr) in agents.iter().enumerate() {
            let mut cmd = child_command(&exe, agent_cpus, &spec.env);
            cmd.args(["udp-agent", "--bind", &addr.to_string()])
                .args(["--joint", &joint.to_string()])
                .args(["--command-bytes", &sizes.command.to_string()])
                .args(["--state-bytes", &sizes.state.to_string()])
                .args(["--state-every", &spec.state_every.to_string()])
                .args(["--timeout-s", &timeout_arg]);
            if let Some(s) = supervisor {
                cmd.args(["--supervisor", &s.to_string()]);
            }
            procs.push(spawn(&format!("udp-agent-{joint}"), cmd, spec.quiet)?);
        }
        // After the children start, so they do not inherit this thread's CPUs; before
        // the receive thread starts, so it does.
        let _pin = spec
            .plant_cpus
            .as_deref()
            .map(pin_this_thread)
            .transpose()?;
        let (replies, handle) = start_receiver(&socket, Arc::clone(&stop_receiving))?;
        receiver = Some(handle);
        let mut link = PlantLink {
            socket: &socket,
            replies,
            send_buf: [0; MAX_DATAGRAM_BYTES],
            send_failures: 0,
        };
        warm_up(&mut link, &agents, sizes.sensor, spec.period, &mut procs)
            .context("the floor's warm-up")?;
        let outcome = measure(&mut link, &agents, sizes, spec.period, tally, spec.ticks)?;
        Ok::<_, anyhow::Error>((outcome, link.send_failures))
    })();
    // Always: end the receive thread (the flag, and a datagram to wake it; its queue is
    // gone with the link), stop the echoes first (their last states reach the supervisor
    // before its stop), then the supervisor, and reap everyone.
    stop_receiving.store(true, Ordering::Relaxed);
    let _ = socket.send_to(&[0], local);
    if let Some(handle) = receiver
        && handle.join().is_err()
    {
        eprintln!("[floor] the receive thread panicked");
    }
    let mut stop = [0u8; MAX_DATAGRAM_BYTES];
    let stop_len = Datagram::stop().write(0, &mut stop)?;
    for to in agents.iter().chain(&supervisor) {
        for _ in 0..STOP_REPEATS {
            // A lost stop leaves the child to its timeout, which the reaping below
            // does not wait for: it kills the child and says so.
            let _ = socket.send_to(&stop[..stop_len], to);
        }
    }
    wait_all(&mut procs, REAP_TIMEOUT);
    let (outcome, send_failures) = run?;
    for p in procs.iter_mut() {
        match p.child.try_wait() {
            Ok(Some(status)) if status.success() => {}
            other => {
                let last = p.last_err.lock().map(|l| l.clone()).unwrap_or_default();
                bail!("{} did not exit cleanly ({other:?}): {last}", p.name);
            }
        }
    }
    let mut agent_reports: Vec<AgentFloorReport> = Vec::with_capacity(spec.joints);
    let mut supervisor_report: Option<SupervisorFloorReport> = None;
    for p in &procs {
        if p.name == "udp-supervisor" {
            supervisor_report =
                Some(document(p).ok_or_else(|| anyhow!("{} printed no document", p.name))?);
        } else {
            agent_reports
                .push(document(p).ok_or_else(|| anyhow!("{} printed no document", p.name))?);
        }
    }
    Ok(TopologyFloor::build(FloorInputs {
        period_ns,
        state_every: spec.state_every,
        supervisor_hz: spec.supervisor_hz,
        sizes,
        tally: outcome.tally.finish(),
        plant_rejected: outcome.rejected,
        plant_send_failures: send_failures,
        agents: agent_reports,
        supervisor: supervisor_report,
    }))
}
