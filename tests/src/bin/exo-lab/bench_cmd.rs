//! `exo-lab bench-loop`: the distributed loop's latency, jitter, CPU and memory, measured
//! against two baselines in the same invocation, one after the other (never at the same
//! time, so they do not compete for the two cores):
//!
//! 1. the floor: a raw UDP round trip on loopback between this process and a child
//!    `exo-lab udp-echo`, with the loop's payload sizes and pacing;
//! 2. the naive baseline: the same ping-pong over zenoh with default settings (a child
//!    `exo-lab zenoh-echo --qos default`, peer mode, explicit loopback endpoints);
//! 3. the project's ping-pong: the same with the project's session settings and control
//!    QoS (`--qos project`), which isolates the transport from the processes' work;
//! 4. the system: the real `sim-plant run --scenario bench` and N `joint-agent run`, in
//!    real time, on a configuration with N AG1 joints written for the run.
//!
//! The pure parts (parsing `/proc`, the configuration, the report) are in
//! [`rehabexos_tests::bench`].

use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, TryRecvError};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use protocol::status::agent::{AgentStatus, AgentSummary};
use protocol::status::plant::{PlantStatus, RunState, RunSummary};
use protocol::{Pacing, SystemConfig};
use rehabexos_tests::bench::{
    AgentFigures, BenchReport, CpuTicks, ECHO_STOP_SEQ, LoadAverage, PayloadBytes, ProcessUse,
    ReportInputs, TransportsOpened, bench_config, cpu_s_per_s, echo_message, echo_seq,
    loop_payload_bytes, parse_loadavg, parse_proc_stat, parse_proc_status_memory,
};
use rehabexos_tests::floor::TopologyFloor;
use rehabexos_tests::procs::try_binary;
use sim_plant::{LatencyHistogram, LatencySummary};
use zenoh::Wait;
use zenoh_driver::Traffic;
use zenoh_driver::session::{Role, ZenohArgs};
use zenoh_driver::spin::SpinMargin;

use crate::floor_cmd::{FloorSpec, topology_floor};
use crate::launch_cmd::{Running, TRANSPORT_LOG_FILTER, spawn, spawn_marked, terminate, wait_all};

/// The key prefix of the benchmark's system run, apart from anything else on the machine.
const BENCH_PREFIX: &str = "rehabexos-bench";

/// Baselines run at most this long unless `--baseline-duration` says otherwise.
const BASELINE_MAX_S: f64 = 10.0;

/// Unmeasured round trips before a baseline's measured ones (connections up, caches warm).
const BASELINE_WARMUP: Duration = Duration::from_millis(500);

/// The longest wait for a baseline's first reply (the echo process starting).
const BASELINE_CONNECT_TIMEOUT: Duration = Duration::from_secs(15);

/// The longest the system run's start-up may take, s: the plant's wait for its agents
/// and a margin.
const START_UP_MAX_S: f64 = 120.0;

/// The plant's `--wait-for-agents-ms` (inside `START_UP_MAX_S`).
const PLANT_WAIT_FOR_AGENTS_MS: u64 = 90_000;

/// How often the system run samples `/proc`.
const PROC_POLL: Duration = Duration::from_millis(200);
/// How `sim-plant run` announces on stderr, just before its first tick, the real-time run
/// of the bench scenario (`sim-plant/src/main.rs`); the CPU window starts there.
const PLANT_RUN_ANNOUNCEMENT: &str = "sim-plant: bench in realtime mode: ";
/// The same for `--supervised`.
const PLANT_ARM_ANNOUNCEMENT: &str = "sim-plant: arm-hold in realtime mode: ";

/// The agents' `--state-every` (their default): the supervisor steps on every 4th
/// sample's state.
const STATE_EVERY: u32 = 4;

/// The joints of `--supervised`: the arm's.
const ARM_JOINTS: usize = 4;

/// The same spin bound the plant uses by default (sim-plant `--spin-max-us`), so the
/// baselines are paced as the plant paces its samples.
const PACING_SPIN_MAX_NS: u64 = 200_000;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Joints (joint-agent processes), 1 ..= 32; every one an AG1 rig.
    #[arg(long, default_value_t = 4)]
    pub joints: usize,
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Length of the system run, s.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Length of each baseline round trip, s (default: --duration, at most 10 s).
    #[arg(long)]
    pub baseline_duration: Option<f64>,
    /// Skip the baselines (the report then has no floor or ratios).
    #[arg(long)]
    pub no_baselines: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Extra environment for every child process, KEY=VALUE (repeatable), e.g.
    /// `ZENOH_RUNTIME='(rx:(worker_threads:1))'`.
    #[arg(long = "env", value_name = "KEY=VALUE")]
    pub env: Vec<String>,
    /// CPUs for the plant and the echo processes (taskset list, e.g. `0`).
    #[arg(long, value_name = "LIST")]
    pub plant_cpus: Option<String>,
    /// CPUs for the agents and the pinging side of the baselines (taskset list). This pins
    /// exo-lab itself, so children started without a CPU list inherit it.
    #[arg(long, value_name = "LIST")]
    pub agent_cpus: Option<String>,
    /// Extra argument for sim-plant run (repeatable), e.g. `--plant-arg=--spin-max-us=0`.
    #[arg(long, value_name = "ARG", allow_hyphen_values = true)]
    pub plant_arg: Vec<String>,
    /// Extra argument for every joint-agent run (repeatable).
    #[arg(long, value_name = "ARG", allow_hyphen_values = true)]
    pub agent_arg: Vec<String>,
    /// Where the zenoh baselines' echo replies: in zenoh's receive callback (receive-thread,
    /// as a real-time joint-agent steps by default) or from a thread fed by a FIFO channel
    /// (control-thread, as `joint-agent --step-on control-thread`).
    #[arg(long, value_enum, default_value_t = EchoOn::ReceiveThread)]
    pub echo_on: EchoOn,
    /// The zenoh link of the system run: `tcp` on loopback, `unix` (unix-domain
    /// stream sockets, one path per process) or `udp` on loopback (unreliable: a lost
    /// datagram is a lost message).
    #[arg(long, value_enum, default_value_t = Link::Tcp)]
    pub link: Link,
    /// zenoh's low-latency transport in the system run (`--zenoh-lowlatency` for the
    /// plant, the agents and this process's session); the report counts the transports
    /// that opened in that mode.
    #[arg(long)]
    pub zenoh_lowlatency: bool,
    /// Run the supervised arm instead of the rig: `sim-plant run --scenario arm-hold`,
    /// the arm's four agents on their own actuators following the supervisor's
    /// setpoints, and the supervisor (the six processes of `exo-lab launch arm-hold`);
    /// the topology floor then has its supervisor-like process, at the supervisor's
    /// rate. Needs --joints 4.
    #[arg(long)]
    pub supervised: bool,
    /// After the loop's run, the deployment's own figures in a run of the supervised arm
    /// of their own: transit times per key (every process with --stamp-transit), then
    /// --estops e-stops timed to torque off on every joint, then J4 killed, timed to
    /// the protective stop of the others.
    #[arg(long)]
    pub deployment: bool,
    /// E-stop trials of --deployment.
    #[arg(long, default_value_t = 20)]
    pub estops: usize,
    /// Let every child print its stderr here (start-up lines, warnings).
    #[arg(long)]
    pub verbose: bool,
    /// SCHED_FIFO at this priority for everything measured: the plant and the agents (their
    /// own `--rt-priority`) and the baselines (this process, whose children inherit it).
    #[command(flatten)]
    pub realtime: zenoh_driver::realtime::RealtimeArgs,
}

/// The zenoh link of the system run (`--link`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Link {
    Tcp,
    Unix,
    Udp,
}

impl Link {
    fn as_str(self) -> &'static str {
        match self {
            Link::Tcp => "tcp",
            Link::Unix => "unix",
            Link::Udp => "udp",
        }
    }

    /// The endpoint a process named `name` listens on: a free port on loopback, or a
    /// socket file of its own in `dir`.
    pub(crate) fn endpoint(self, dir: &Path, name: &str) -> anyhow::Result<String> {
        Ok(match self {
            Link::Tcp | Link::Udp => {
                let port = zenoh_driver::free_loopback_port().context("finding a free port")?;
                format!("{}/127.0.0.1:{port}", self.as_str())
            }
            Link::Unix => format!(
                "unixsock-stream/{}",
                dir.join(format!("{name}.sock")).display()
            ),
        })
    }
}

/// Which thread of the zenoh echo replies (`--echo-on`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EchoOn {
    ReceiveThread,
    ControlThread,
}

impl EchoOn {
    fn as_str(self) -> &'static str {
        match self {
            EchoOn::ReceiveThread => "receive-thread",
            EchoOn::ControlThread => "control-thread",
        }
    }
}

/// Which zenoh settings a ping-pong uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EchoQos {
    /// `zenoh::Config::default()` in peer mode on explicit endpoints, default publishers.
    Default,
    /// The project's session settings and control QoS (RealTime, Drop, not express).
    Project,
}

#[derive(Debug, clap::Args)]
pub struct UdpEchoArgs {
    /// Address to bind, e.g. 127.0.0.1:40000.
    #[arg(long)]
    pub bind: String,
    /// Bytes of each reply.
    #[arg(long)]
    pub reply_bytes: usize,
    /// Exit after this long even without a stop message, s.
    #[arg(long, default_value_t = 120.0)]
    pub timeout_s: f64,
}

#[derive(Debug, clap::Args)]
pub struct ZenohEchoArgs {
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:40000.
    #[arg(long)]
    pub listen: String,
    #[arg(long)]
    pub reply_bytes: usize,
    #[arg(long, value_enum, default_value_t = EchoQos::Default)]
    pub qos: EchoQos,
    /// Key prefix of the ping and pong keys.
    #[arg(long, default_value = "bench-echo")]
    pub prefix: String,
    #[arg(long, default_value_t = 120.0)]
    pub timeout_s: f64,
    /// Reply from zenoh's receive callback instead of a thread fed by a FIFO channel
    /// (measures the cost of the hand-off a joint-agent makes).
    #[arg(long)]
    pub in_callback: bool,
}

fn ping_key(prefix: &str) -> String {
    format!("{prefix}/ping")
}

fn pong_key(prefix: &str) -> String {
    format!("{prefix}/pong")
}

/// A zenoh session for one side of a ping-pong.
fn echo_session(
    qos: EchoQos,
    listen: &str,
    connect: Option<&str>,
) -> anyhow::Result<zenoh::Session> {
    let config = match qos {
        EchoQos::Default => {
            let mut config = zenoh::Config::default();
            let mut set = |key: &str, value: String| {
                config
                    .insert_json5(key, &value)
                    .map_err(|e| anyhow!("zenoh config {key} = {value}: {e}"))
            };
            set("mode", String::from("\"peer\""))?;
            set("listen/endpoints", serde_json::to_string(&[listen])?)?;
            let connect: Vec<&str> = connect.into_iter().collect();
            set("connect/endpoints", serde_json::to_string(&connect)?)?;
            // Explicit endpoints only: nothing else on the machine joins the pair.
            set("scouting/multicast/enabled", String::from("false"))?;
            config
        }
        EchoQos::Project => ZenohArgs {
            listen: vec![listen.to_owned()],
            connect: connect.into_iter().map(str::to_owned).collect(),
            ..ZenohArgs::default()
        }
        .to_config(Role::Member)?,
    };
    zenoh::open(config)
        .wait()
        .map_err(|e| anyhow!("opening the zenoh session: {e}"))
}

fn echo_publisher(
    session: &zenoh::Session,
    qos: EchoQos,
    key: String,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    match qos {
        EchoQos::Default => session.declare_publisher(key).wait(),
        EchoQos::Project => zenoh_driver::qos::declare_publisher(
            session,
            key,
            Traffic::Control,
            Pacing::RealTime,
            zenoh_driver::qos::wire_encoding(),
        ),
    }
    .map_err(|e| anyhow!("declaring the publisher: {e}"))
}

/// `exo-lab udp-echo`: answers every datagram with one of `--reply-bytes` carrying the
/// same sequence number, until a stop message or the timeout.
pub fn udp_echo(args: &UdpEchoArgs) -> anyhow::Result<()> {
    let socket = UdpSocket::bind(&args.bind).with_context(|| format!("binding {}", args.bind))?;
    socket
        .set_read_timeout(Some(Duration::from_millis(100)))
        .context("setting the read timeout")?;
    let end = Instant::now() + Duration::from_secs_f64(args.timeout_s);
    let mut buf = [0u8; 2048];
    let mut reply = Vec::with_capacity(args.reply_bytes);
    while Instant::now() < end {
        let (len, from) = match socket.recv_from(&mut buf) {
            Ok(r) => r,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => return Err(e).context("receiving"),
        };
        let Some(seq) = echo_seq(&buf[..len]) else {
            continue;
        };
        if seq == ECHO_STOP_SEQ {
            return Ok(());
        }
        echo_message(seq, args.reply_bytes, &mut reply);
        socket.send_to(&reply, from).context("replying")?;
    }
    Ok(())
}

/// `exo-lab zenoh-echo`: the same over zenoh. Receives on a FIFO channel in its own
/// thread and replies from there, as a joint-agent does.
pub fn zenoh_echo(args: &ZenohEchoArgs) -> anyhow::Result<()> {
    let session = echo_session(args.qos, &args.listen, None)?;
    if args.in_callback {
        return zenoh_echo_in_callback(args, session);
    }
    let subscriber = session
        .declare_subscriber(ping_key(&args.prefix))
        .with(zenoh::handlers::FifoChannel::new(
            zenoh_driver::qos::SENSOR_QUEUE_DEPTH,
        ))
        .wait()
        .map_err(|e| anyhow!("subscribing: {e}"))?;
    let publisher = echo_publisher(&session, args.qos, pong_key(&args.prefix))?;
    let end = Instant::now() + Duration::from_secs_f64(args.timeout_s);
    let mut reply = Vec::with_capacity(args.reply_bytes);
    while Instant::now() < end {
        let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let Some(seq) = echo_seq(&sample.payload().to_bytes()) else {
            continue;
        };
        if seq == ECHO_STOP_SEQ {
            break;
        }
        echo_message(seq, args.reply_bytes, &mut reply);
        publisher
            .put(reply.clone())
            .wait()
            .map_err(|e| anyhow!("replying: {e}"))?;
    }
    drop(subscriber);
    let _ = session.close().wait();
    Ok(())
}

/// The echo answering on zenoh's receive thread, inside the subscriber's callback.
fn zenoh_echo_in_callback(args: &ZenohEchoArgs, session: zenoh::Session) -> anyhow::Result<()> {
    let publisher = echo_publisher(&session, args.qos, pong_key(&args.prefix))?;
    let (stop_tx, stop_rx) = mpsc::sync_channel::<()>(1);
    let reply_bytes = args.reply_bytes;
    let reply = std::sync::Mutex::new(Vec::with_capacity(reply_bytes));
    let subscriber = session
        .declare_subscriber(ping_key(&args.prefix))
        .callback(move |sample| {
            let Some(seq) = echo_seq(&sample.payload().to_bytes()) else {
                return;
            };
            if seq == ECHO_STOP_SEQ {
                let _ = stop_tx.try_send(());
                return;
            }
            // Only this callback takes the lock: it is never contended.
            let Ok(mut reply) = reply.lock() else {
                return;
            };
            echo_message(seq, reply_bytes, &mut reply);
            let _ = publisher.put(reply.clone()).wait();
        })
        .wait()
        .map_err(|e| anyhow!("subscribing: {e}"))?;
    let _ = stop_rx.recv_timeout(Duration::from_secs_f64(args.timeout_s));
    drop(subscriber);
    let _ = session.close().wait();
    Ok(())
}

/// The pinging side of a baseline.
trait EchoLink {
    fn send(&mut self, seq: u64) -> anyhow::Result<()>;
    /// One reply, waiting at most `timeout`: its sequence number and arrival time.
    fn recv(&mut self, timeout: Duration) -> anyhow::Result<Option<(u64, Instant)>>;
    fn try_recv(&mut self) -> anyhow::Result<Option<(u64, Instant)>>;
}

/// The pinging side of the UDP floor. Replies are taken by a thread of their own that
/// blocks on the socket and stamps each on arrival, handing them over a channel: waiting
/// on the socket with a receive timeout instead would sleep in whole scheduler ticks
/// (`SO_RCVTIMEO` is kept in jiffies), 4-8 ms for a 100 us wait.
struct UdpLink {
    socket: UdpSocket,
    message: Vec<u8>,
    ping_bytes: usize,
    replies: Receiver<(u64, Instant)>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl UdpLink {
    fn new(socket: UdpSocket, ping_bytes: usize) -> anyhow::Result<Self> {
        let reader_socket = socket.try_clone().context("cloning the UDP socket")?;
        // The reader wakes at least this often to see the stop.
        reader_socket
            .set_read_timeout(Some(Duration::from_millis(50)))
            .context("setting the read timeout")?;
        let (tx, replies) = mpsc::sync_channel(4096);
        let stop = Arc::new(AtomicBool::new(false));
        let reader = {
            let stop = Arc::clone(&stop);
            std::thread::Builder::new()
                .name("udp-floor-rx".to_owned())
                .spawn(move || {
                    let mut buf = [0u8; 2048];
                    while !stop.load(Ordering::Relaxed) {
                        // Errors (a timeout, "connection refused" before the echo binds)
                        // only mean no reply this time.
                        if let Ok(len) = reader_socket.recv(&mut buf) {
                            let at = Instant::now();
                            if let Some(seq) = echo_seq(&buf[..len]) {
                                let _ = tx.try_send((seq, at));
                            }
                        }
                    }
                })
                .context("starting the UDP reader thread")?
        };
        Ok(Self {
            socket,
            message: Vec::new(),
            ping_bytes,
            replies,
            stop,
            reader: Some(reader),
        })
    }
}

impl Drop for UdpLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(reader) = self.reader.take() {
            let _ = reader.join();
        }
    }
}

impl EchoLink for UdpLink {
    fn send(&mut self, seq: u64) -> anyhow::Result<()> {
        echo_message(seq, self.ping_bytes, &mut self.message);
        match self.socket.send(&self.message) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Ok(()),
            Err(e) => Err(e).context("sending a ping"),
        }
    }

    fn recv(&mut self, timeout: Duration) -> anyhow::Result<Option<(u64, Instant)>> {
        match self.replies.recv_timeout(timeout) {
            Ok(r) => Ok(Some(r)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => bail!("the UDP reader stopped"),
        }
    }

    fn try_recv(&mut self) -> anyhow::Result<Option<(u64, Instant)>> {
        match self.replies.try_recv() {
            Ok(r) => Ok(Some(r)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => bail!("the UDP reader stopped"),
        }
    }
}

struct ZenohLink {
    publisher: zenoh::pubsub::Publisher<'static>,
    replies: Receiver<(u64, Instant)>,
    message: Vec<u8>,
    ping_bytes: usize,
}

impl EchoLink for ZenohLink {
    fn send(&mut self, seq: u64) -> anyhow::Result<()> {
        echo_message(seq, self.ping_bytes, &mut self.message);
        self.publisher
            .put(self.message.clone())
            .wait()
            .map_err(|e| anyhow!("sending a ping: {e}"))
    }

    fn recv(&mut self, timeout: Duration) -> anyhow::Result<Option<(u64, Instant)>> {
        match self.replies.recv_timeout(timeout) {
            Ok(r) => Ok(Some(r)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => bail!("the reply subscriber closed"),
        }
    }

    fn try_recv(&mut self) -> anyhow::Result<Option<(u64, Instant)>> {
        match self.replies.try_recv() {
            Ok(r) => Ok(Some(r)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => bail!("the reply subscriber closed"),
        }
    }
}

/// Round trips paced as the plant paces its samples: one ping per period at a deadline
/// counted from the start, sleeping until a margin before it and spinning the rest, the
/// replies taken in meanwhile. Warm-up pings (before the first reply, and
/// [`BASELINE_WARMUP`] after it) are not measured.
fn pace(link: &mut dyn EchoLink, period: Duration, ticks: u64) -> anyhow::Result<LatencySummary> {
    const WARMUP_BASE: u64 = 1 << 62;
    let mut spin = SpinMargin::with_max_ns(PACING_SPIN_MAX_NS);
    // Warm-up: until the first reply, then a little more.
    let start = Instant::now();
    let mut warm_until: Option<Instant> = None;
    let mut seq = WARMUP_BASE;
    loop {
        let now = Instant::now();
        if warm_until.is_some_and(|t| now >= t) {
            break;
        }
        if warm_until.is_none() && now - start > BASELINE_CONNECT_TIMEOUT {
            bail!("no reply within {BASELINE_CONNECT_TIMEOUT:?}");
        }
        link.send(seq)?;
        seq += 1;
        let next = now + period;
        while let Some(remaining) = next.checked_duration_since(Instant::now()) {
            if link.recv(remaining)?.is_some() && warm_until.is_none() {
                warm_until = Some(Instant::now() + BASELINE_WARMUP);
            }
        }
    }
    let len = usize::try_from(ticks).context("too many ticks")?;
    let mut sent_at: Vec<Option<Instant>> = vec![None; len];
    let mut histogram = LatencyHistogram::new();
    let mut take = |reply: Option<(u64, Instant)>, sent_at: &mut Vec<Option<Instant>>| {
        if let Some((seq, at)) = reply
            && let Some(slot) = usize::try_from(seq).ok().and_then(|i| sent_at.get_mut(i))
            && let Some(sent) = slot.take()
        {
            histogram.record_ns(u64::try_from((at - sent).as_nanos()).unwrap_or(u64::MAX));
        }
    };
    let start = Instant::now();
    for (tick, slot) in (0..ticks).zip(0..len) {
        let deadline = start + period.mul_f64(tick as f64);
        loop {
            let now = Instant::now();
            let Some(remaining) = deadline.checked_duration_since(now) else {
                break;
            };
            let margin = Duration::from_nanos(spin.margin_ns());
            if remaining > margin {
                let wake = now + (remaining - margin);
                let reply = link.recv(remaining - margin)?;
                if reply.is_none() {
                    let overshoot = Instant::now().saturating_duration_since(wake);
                    spin.record_overshoot_ns(
                        u64::try_from(overshoot.as_nanos()).unwrap_or(u64::MAX),
                    );
                }
                take(reply, &mut sent_at);
            } else {
                while Instant::now() < deadline {
                    let reply = link.try_recv()?;
                    take(reply, &mut sent_at);
                }
                break;
            }
        }
        sent_at[slot] = Some(Instant::now());
        link.send(tick)?;
    }
    // The last replies.
    let end = Instant::now() + Duration::from_millis(200);
    while let Some(remaining) = end.checked_duration_since(Instant::now()) {
        let reply = link.recv(remaining)?;
        take(reply, &mut sent_at);
    }
    Ok(histogram.summary())
}

/// A child process's command line: the program, under `taskset` when CPUs are given,
/// with the extra environment.
pub(crate) fn child_command(
    program: &Path,
    cpus: Option<&str>,
    env: &[(String, String)],
) -> Command {
    let mut cmd = match cpus {
        Some(list) => {
            let mut c = Command::new("taskset");
            c.arg("-c").arg(list).arg(program);
            c
        }
        None => Command::new(program),
    };
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd
}

pub(crate) fn parse_env(pairs: &[String]) -> anyhow::Result<Vec<(String, String)>> {
    pairs
        .iter()
        .map(|p| {
            p.split_once('=')
                .map(|(k, v)| (k.to_owned(), v.to_owned()))
                .ok_or_else(|| anyhow!("--env {p:?}: expected KEY=VALUE"))
        })
        .collect()
}

/// Pins this process (the pinging side of the baselines) with taskset, if asked.
fn pin_self(cpus: Option<&str>) -> anyhow::Result<()> {
    if let Some(list) = cpus {
        let status = Command::new("taskset")
            .args(["-p", "-c", list, &std::process::id().to_string()])
            .stdout(std::process::Stdio::null())
            .status()
            .context("running taskset")?;
        if !status.success() {
            bail!("taskset -p -c {list} failed: {status}");
        }
    }
    Ok(())
}

struct Baselines {
    topology: Option<TopologyFloor>,
    floor: LatencySummary,
    naive: LatencySummary,
    project: LatencySummary,
}

fn baselines(
    args: &BenchArgs,
    env: &[(String, String)],
    payload: PayloadBytes,
    period: Duration,
    ticks: u64,
) -> anyhow::Result<Baselines> {
    let exe = std::env::current_exe().context("finding exo-lab's own path")?;
    let quiet = !args.verbose;

    // The topology floor: the system's shape in raw UDP.
    let topology = topology_floor(&FloorSpec {
        joints: args.joints,
        period,
        ticks,
        supervisor_hz: args.supervised.then(|| args.rate / f64::from(STATE_EVERY)),
        state_every: STATE_EVERY,
        plant_cpus: args.plant_cpus.clone(),
        agent_cpus: args.agent_cpus.clone(),
        env: env.to_vec(),
        quiet,
    })
    .context("the topology floor")?;

    // The two-process floor: raw UDP.
    let port = zenoh_driver::free_loopback_port().context("finding a free port")?;
    let bind = format!("127.0.0.1:{port}");
    let mut cmd = child_command(&exe, args.plant_cpus.as_deref(), env);
    cmd.args(["udp-echo", "--bind", &bind, "--reply-bytes"])
        .arg(payload.command.to_string());
    let mut echo = spawn("udp-echo", cmd, quiet)?;
    let socket = UdpSocket::bind("127.0.0.1:0").context("binding the UDP pinger")?;
    socket.connect(&bind).context("connecting the UDP pinger")?;
    let mut link = UdpLink::new(socket, payload.sensor)?;
    eprintln!("[bench] floor: raw UDP round trip, {ticks} pings...");
    let floor = pace(&mut link, period, ticks);
    let _ = link.send(ECHO_STOP_SEQ);
    wait_all(std::slice::from_mut(&mut echo), Duration::from_secs(2));
    let floor = floor.context("the UDP floor")?;

    let zenoh = |qos: EchoQos, name: &str| -> anyhow::Result<LatencySummary> {
        let port = zenoh_driver::free_loopback_port().context("finding a free port")?;
        let listen = format!("tcp/127.0.0.1:{port}");
        let prefix = format!("bench-echo-{}-{port}", std::process::id());
        let qos_name = match qos {
            EchoQos::Default => "default",
            EchoQos::Project => "project",
        };
        let mut cmd = child_command(&exe, args.plant_cpus.as_deref(), env);
        cmd.args(["zenoh-echo", "--listen", &listen, "--qos", qos_name])
            .args(["--prefix", &prefix, "--reply-bytes"])
            .arg(payload.command.to_string());
        if args.echo_on == EchoOn::ReceiveThread {
            cmd.arg("--in-callback");
        }
        let mut echo = spawn(name, cmd, quiet)?;
        let session = echo_session(qos, "tcp/127.0.0.1:0", Some(&listen))?;
        let (tx, rx) = mpsc::sync_channel(4096);
        let subscriber = session
            .declare_subscriber(pong_key(&prefix))
            .callback(move |sample| {
                let at = Instant::now();
                if let Some(seq) = echo_seq(&sample.payload().to_bytes()) {
                    let _ = tx.try_send((seq, at));
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscribing to the replies: {e}"))?;
        let publisher = echo_publisher(&session, qos, ping_key(&prefix))?;
        let mut link = ZenohLink {
            publisher,
            replies: rx,
            message: Vec::new(),
            ping_bytes: payload.sensor,
        };
        eprintln!("[bench] {name}: zenoh ping-pong ({qos_name} settings), {ticks} pings...");
        let result = pace(&mut link, period, ticks);
        let _ = link.send(ECHO_STOP_SEQ);
        wait_all(std::slice::from_mut(&mut echo), Duration::from_secs(3));
        drop(subscriber);
        drop(link);
        let _ = session.close().wait();
        result.with_context(|| format!("the {name} ping-pong"))
    };
    let naive = zenoh(EchoQos::Default, "naive")?;
    let project = zenoh(EchoQos::Project, "project")?;
    Ok(Baselines {
        topology: Some(topology),
        floor,
        naive,
        project,
    })
}

fn read_load() -> LoadAverage {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| parse_loadavg(&t).ok())
        .unwrap_or_default()
}

/// Clock ticks per second of `/proc/PID/stat` (`getconf CLK_TCK`; 100 on Linux).
fn clock_ticks_per_s() -> u64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100)
}

/// One reading of a process.
#[derive(Debug, Clone, Copy)]
struct Reading {
    cpu: CpuTicks,
    rss_kib: Option<u64>,
    hwm_kib: Option<u64>,
}

fn read_process(pid: u32) -> Option<Reading> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let cpu = parse_proc_stat(&stat).ok()?;
    let memory = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|t| parse_proc_status_memory(&t).ok());
    Some(Reading {
        cpu,
        rss_kib: memory.map(|m| m.rss_kib),
        hwm_kib: memory.map(|m| m.hwm_kib),
    })
}

/// First and last reading of every process over the window while the plant runs.
#[derive(Debug, Default)]
struct Window {
    start: Option<(Instant, Vec<Option<Reading>>)>,
    end: Option<(Instant, Vec<Option<Reading>>)>,
}

/// The last line of a process's output that reads as its summary document `T`.
pub(crate) fn last_document<T: serde::de::DeserializeOwned>(text: &str) -> Option<T> {
    text.lines()
        .rev()
        .find_map(|l| serde_json::from_str::<T>(l).ok())
}

pub fn bench_loop(args: &BenchArgs) -> anyhow::Result<()> {
    protocol::validate::positive("--rate", args.rate)?;
    protocol::validate::positive("--duration", args.duration)?;
    let period_s = 1.0 / args.rate;
    let period = Duration::from_secs_f64(period_s);
    let baseline_s = args
        .baseline_duration
        .unwrap_or(args.duration.min(BASELINE_MAX_S));
    protocol::validate::positive("--baseline-duration", baseline_s)?;
    let env = parse_env(&args.env)?;
    if args.supervised && args.joints != ARM_JOINTS {
        bail!(
            "--supervised runs the arm, whose joints are four: give --joints {ARM_JOINTS} (not {})",
            args.joints
        );
    }
    let config = bench_config(&SystemConfig::embedded()?, args.joints)?;
    let payload = loop_payload_bytes()?;
    let plant_bin = try_binary("sim-plant").map_err(anyhow::Error::msg)?;
    let agent_bin = try_binary("joint-agent").map_err(anyhow::Error::msg)?;
    let dir = std::env::temp_dir().join(format!("exo-lab-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let config_path = dir.join("rehabexos-bench.toml");
    std::fs::write(&config_path, toml::to_string(&config)?)
        .with_context(|| format!("writing {}", config_path.display()))?;
    let result = run(
        args,
        &env,
        &config_path,
        &plant_bin,
        &agent_bin,
        payload,
        period,
        baseline_s,
    );
    let _ = std::fs::remove_dir_all(&dir);
    let mut report = result?;
    if args.deployment {
        let supervisor_bin = try_binary("supervisor").map_err(anyhow::Error::msg)?;
        report.deployment = Some(
            crate::deployment_cmd::deployment_run(
                args,
                &env,
                Duration::from_secs_f64(period_s),
                args.estops,
                (&plant_bin, &agent_bin, &supervisor_bin),
            )
            .context("the deployment run")?,
        );
    }
    for line in report.lines() {
        eprintln!("[bench] {line}");
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run(
    args: &BenchArgs,
    env: &[(String, String)],
    config_path: &Path,
    plant_bin: &Path,
    agent_bin: &Path,
    payload: PayloadBytes,
    period: Duration,
    baseline_s: f64,
) -> anyhow::Result<BenchReport> {
    let period_s = period.as_secs_f64();
    let load_before = read_load();
    pin_self(args.agent_cpus.as_deref())?;
    args.realtime
        .apply_for("exo-lab bench-loop")
        .context("--rt-priority")?;
    let rt_args = args.realtime.child_args();
    let empty = LatencyHistogram::new().summary();
    let baselines = if args.no_baselines {
        Baselines {
            topology: None,
            floor: empty,
            naive: empty,
            project: empty,
        }
    } else {
        let ticks = (baseline_s / period_s).round() as u64;
        baselines(args, env, payload, period, ticks)?
    };

    // The system run.
    let quiet = !args.verbose;
    let sockets = config_path.parent().unwrap_or(Path::new("."));
    let hub = args.link.endpoint(sockets, "hub")?;
    let config_arg = config_path.to_string_lossy().into_owned();
    let period_arg = period_s.to_string();
    let mut procs: Vec<Running> = Vec::new();
    let mut plant = child_command(plant_bin, args.plant_cpus.as_deref(), env);
    let scenario = if args.supervised { "arm-hold" } else { "bench" };
    plant.args(["run", "--scenario", scenario, "--timing", "realtime"]);
    plant.arg("--summary");
    if !args.supervised {
        plant.args(["--config", &config_arg]);
    }
    plant.args(["--period", &period_arg]);
    plant.args(["--duration", &args.duration.to_string(), "-l", &hub]);
    plant.args(["--prefix", BENCH_PREFIX]);
    // A --plant-arg may set its own wait.
    if !args
        .plant_arg
        .iter()
        .any(|a| a.starts_with("--wait-for-agents-ms"))
    {
        plant.args([
            "--wait-for-agents-ms",
            &PLANT_WAIT_FOR_AGENTS_MS.to_string(),
        ]);
    }
    if args.zenoh_lowlatency {
        plant.arg("--zenoh-lowlatency");
    }
    log_transports(&mut plant, env);
    plant.args(&rt_args);
    plant.args(&args.plant_arg);
    procs.push(spawn_marked(
        "sim-plant",
        plant,
        quiet,
        Some(if args.supervised {
            PLANT_ARM_ANNOUNCEMENT
        } else {
            PLANT_RUN_ANNOUNCEMENT
        }),
    )?);
    if args.supervised {
        let supervisor_bin = try_binary("supervisor").map_err(anyhow::Error::msg)?;
        let mut supervisor = child_command(&supervisor_bin, args.agent_cpus.as_deref(), env);
        supervisor.args(["run", "--timing", "realtime", "--summary"]);
        supervisor.args(["--plant-period", &period_arg]);
        supervisor.args([
            "--duration",
            &(args.duration + 2.0 * START_UP_MAX_S).to_string(),
        ]);
        supervisor.args(["-e", &hub, "--prefix", BENCH_PREFIX]);
        if args.link != Link::Tcp {
            supervisor.args(["-l", &args.link.endpoint(sockets, "supervisor")?]);
        }
        if args.zenoh_lowlatency {
            supervisor.arg("--zenoh-lowlatency");
        }
        log_transports(&mut supervisor, env);
        supervisor.args(&rt_args);
        procs.push(spawn("supervisor", supervisor, quiet)?);
    }
    let embedded = SystemConfig::embedded()?;
    let joints: Vec<String> = (1..=args.joints).map(|n| format!("J{n}")).collect();
    for joint in &joints {
        let mut agent = child_command(agent_bin, args.agent_cpus.as_deref(), env);
        agent.args(["run", "--joint", joint, "--timing", "realtime", "--summary"]);
        agent.args(["--period", &period_arg]);
        if args.supervised {
            // The arm's own actuators; the supervisor's setpoints (no --setpoint).
            if embedded
                .joint_actuator(joint)
                .is_ok_and(|a| a.friction.is_some())
            {
                agent.arg("--friction-model");
            }
        } else {
            agent.args(["--config", &config_arg]);
            agent.args(["--setpoint", "paper", "--friction-model"]);
        }
        // Only a backstop should this process die: the run ends when the plant does and
        // every agent is then told to stop. Past the hard limit below, counted from the
        // agent's own start, so a slow start-up (32 agents on two cores took over a
        // minute) cannot end an agent while the plant still runs.
        agent.args([
            "--duration",
            &(args.duration + 2.0 * START_UP_MAX_S).to_string(),
        ]);
        agent.args(["-e", &hub, "--prefix", BENCH_PREFIX]);
        // On tcp the agents keep their default listener (a free loopback port), so an
        // `--agent-arg=--mode=client` can still drop it.
        if args.link != Link::Tcp {
            agent.args(["-l", &args.link.endpoint(sockets, joint)?]);
        }
        if args.zenoh_lowlatency {
            agent.arg("--zenoh-lowlatency");
        }
        log_transports(&mut agent, env);
        agent.args(&rt_args);
        agent.args(&args.agent_arg);
        procs.push(spawn(joint, agent, quiet)?);
    }
    eprintln!(
        "[bench] system: sim-plant and {} joint-agents at {} Hz for {} s (hub {hub})...",
        args.joints, args.rate, args.duration
    );

    let zargs = ZenohArgs {
        connect: vec![hub.clone()],
        listen: match args.link {
            Link::Tcp => Vec::new(),
            Link::Unix | Link::Udp => vec![args.link.endpoint(sockets, "exo-lab")?],
        },
        prefix: BENCH_PREFIX.to_owned(),
        lowlatency: args.zenoh_lowlatency,
        ..ZenohArgs::default()
    };
    let session = zargs
        .open(Role::Member)
        .context("opening the benchmark's zenoh session")?;
    let statuses = session
        .declare_subscriber(format!("{BENCH_PREFIX}/*/status"))
        .with(zenoh::handlers::FifoChannel::new(4096))
        .wait()
        .map_err(|e| anyhow!("subscribing to the statuses: {e}"))?;
    let plant_status_key = format!("{BENCH_PREFIX}/plant/status");
    let mut agents: BTreeMap<String, AgentFigures> = joints
        .iter()
        .map(|j| (j.clone(), AgentFigures::default()))
        .collect();
    let pids: Vec<u32> = procs.iter().map(|p| p.child.id()).collect();
    let mut window = Window::default();
    let mut plant_running = false;
    let mut measured_from = "";
    let run = Duration::from_secs_f64(args.duration);
    let hard_limit = Instant::now() + Duration::from_secs_f64(args.duration + START_UP_MAX_S);
    let mut next_poll = Instant::now();
    let mut failure: Option<String> = None;
    loop {
        while let Ok(Some(sample)) = statuses.recv_timeout(Duration::from_millis(20)) {
            let text = sample.payload().try_to_string().unwrap_or_default();
            // A status that does not read as its document is skipped, as garbage is.
            if sample.key_expr().as_str() == plant_status_key {
                if let Ok(status) = serde_json::from_str::<PlantStatus>(&text) {
                    plant_running = status.state == RunState::Running;
                }
            } else if let Ok(status) = serde_json::from_str::<AgentStatus>(&text)
                && let Some(a) = agents.get_mut(&status.joint.to_string())
            {
                a.take_timing(&status.loop_timing);
            }
        }
        let now = Instant::now();
        if now >= next_poll {
            next_poll = now + PROC_POLL;
            // The announcement first: under overload the plant's statuses may never reach
            // this session (32 joints on two cores), its stderr always does.
            let announced = procs
                .first()
                .and_then(|p| p.marked_at.lock().ok().and_then(|at| *at));
            let in_run = match announced {
                Some(at) => {
                    measured_from = "announcement";
                    now >= at && now <= at + run
                }
                None => {
                    if plant_running {
                        measured_from = "status";
                    }
                    plant_running
                }
            };
            if in_run {
                let readings: Vec<Option<Reading>> =
                    pids.iter().map(|&pid| read_process(pid)).collect();
                if window.start.is_none() {
                    window.start = Some((now, readings));
                } else {
                    window.end = Some((now, readings));
                }
            }
        }
        let mut plant_done = false;
        for p in procs.iter_mut() {
            if let Ok(Some(status)) = p.child.try_wait() {
                if p.name == "sim-plant" && status.success() {
                    plant_done = true;
                } else {
                    let last = p.last_err.lock().map(|l| l.clone()).unwrap_or_default();
                    failure = Some(format!("{} exited early ({status}): {last}", p.name));
                }
            }
        }
        if failure.is_some() || plant_done || now > hard_limit {
            break;
        }
    }
    for p in procs.iter_mut() {
        terminate(p);
    }
    wait_all(&mut procs, Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(200));
    drop(statuses);
    let _ = session.close().wait();
    let load_after = read_load();
    if let Some(f) = failure {
        bail!("{f}");
    }

    let transports: BTreeMap<String, TransportsOpened> = procs
        .iter()
        .map(|p| {
            let opened = p.transports.lock().map(|t| *t).unwrap_or_default();
            (p.name.clone(), opened)
        })
        .collect();
    let mut plant_summary: Option<RunSummary> = None;
    for p in &procs {
        let text = p.stdout.lock().map(|s| s.clone()).unwrap_or_default();
        if p.name == "sim-plant" {
            plant_summary = last_document(&text);
        } else if let Some(a) = agents.get_mut(&p.name)
            && let Some(summary) = last_document::<AgentSummary>(&text)
        {
            a.take_summary(&summary);
        }
    }
    let Some(plant_summary) = plant_summary else {
        bail!("the plant printed no summary");
    };
    let ticks_per_s = clock_ticks_per_s();
    let mut processes = BTreeMap::new();
    let mut measured_wall_s = 0.0;
    if let (Some((t0, first)), Some((t1, last))) = (&window.start, &window.end) {
        measured_wall_s = (*t1 - *t0).as_secs_f64();
        for (i, p) in procs.iter().enumerate() {
            let (a, b) = (
                first.get(i).copied().flatten(),
                last.get(i).copied().flatten(),
            );
            processes.insert(
                p.name.clone(),
                ProcessUse {
                    cpu_s_per_s: a
                        .zip(b)
                        .and_then(|(a, b)| cpu_s_per_s(a.cpu, b.cpu, ticks_per_s, measured_wall_s)),
                    rss_kib: b.and_then(|r| r.rss_kib),
                    hwm_kib: b.and_then(|r| r.hwm_kib),
                },
            );
        }
    }
    let mut settings = BTreeMap::new();
    settings.insert("env".to_owned(), args.env.join(" "));
    settings.insert(
        "plant_cpus".to_owned(),
        args.plant_cpus.clone().unwrap_or_default(),
    );
    settings.insert(
        "agent_cpus".to_owned(),
        args.agent_cpus.clone().unwrap_or_default(),
    );
    settings.insert("plant_args".to_owned(), args.plant_arg.join(" "));
    settings.insert("agent_args".to_owned(), args.agent_arg.join(" "));
    settings.insert("echo_on".to_owned(), args.echo_on.as_str().to_owned());
    settings.insert("link".to_owned(), args.link.as_str().to_owned());
    settings.insert("supervised".to_owned(), args.supervised.to_string());
    settings.insert(
        "zenoh_lowlatency".to_owned(),
        args.zenoh_lowlatency.to_string(),
    );
    settings.insert(
        "rt_priority".to_owned(),
        args.realtime
            .rt_priority
            .map_or_else(String::new, |p| p.to_string()),
    );
    Ok(BenchReport::build(ReportInputs {
        joints: args.joints,
        rate_hz: args.rate,
        duration_s: args.duration,
        baseline_duration_s: if args.no_baselines { 0.0 } else { baseline_s },
        payload,
        plant_summary,
        agents,
        processes,
        measured_wall_s,
        measured_from: measured_from.to_owned(),
        topology: baselines.topology,
        floor: baselines.floor,
        naive: baselines.naive,
        project: (!args.no_baselines).then_some(baselines.project),
        load_before,
        load_after,
        settings,
        transports,
    }))
}

/// Has a child's zenoh log every unicast transport it opens with its mode
/// ([`TRANSPORT_LOG_FILTER`]), unless `--env` gave a `RUST_LOG` of its own.
pub(crate) fn log_transports(cmd: &mut Command, env: &[(String, String)]) {
    if !env.iter().any(|(k, _)| k == "RUST_LOG") {
        cmd.env("RUST_LOG", TRANSPORT_LOG_FILTER);
    }
}
