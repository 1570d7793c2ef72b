//! `joint-agent`: the per-joint controller process (`run`) and its offline design
//! command (`design`).
//!
//! `run` is a thin shell around [`joint_agent::AgentCore`]: it opens the Zenoh session,
//! declares the agent's keys, and runs one named control thread that feeds the core what
//! arrives (sensor samples, setpoints, supervisor commands, clock ticks) and publishes what
//! it returns. Nothing in the loop waits on the network beyond the sensor receive timeout
//! (one period at most); a failed put is counted, not fatal.
//!
//! In real time (`--step-on auto`, the default, or `receive-thread`) the step runs inside
//! zenoh's receive callback instead, which saves the wake-up of a second thread per
//! sample (measured: see [`cli::StepOn`]); the control thread then only
//! keeps time once a period. With no queue to skip to the newest sample, a sample that
//! arrives more than a period later than the quickest recent one
//! ([`joint_agent::freshness`]) is not stepped at once: it waits for that visit, and a
//! newer sample arriving first replaces it, so a backlog costs one step, not one each. The two share the loop's state under one
//! mutex, which the callback finds free except during that once-a-period visit.
//!
//! Live tuning: a named designer thread answers the `<joint>/tune` queryable. It designs
//! and validates the requested regulator ([`joint_agent::retune::design_candidate`]) and
//! hands an accepted one to the control thread over a channel; the control thread picks
//! it up between two steps without blocking (`try_recv`), installs it bumplessly and
//! tells the designer, which then answers the query. `tune` is the operator's client.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use clap::{Parser, Subcommand};
use cli::{ParamArgs, RunArgs, StepOn, resolve};
use joint_agent::blackbox::{self, Event as BbEvent};
use joint_agent::cadence::{SetpointAnswer, StateCadence};
use joint_agent::freshness::{Arrival, LateGate};
use joint_agent::io::{IoError, JointIo};
use joint_agent::report::DesignReport;
use joint_agent::retune::{Candidate, DesignInputs, TuneChange, TuneRules, design_candidate};
use joint_agent::{AgentCore, design_continuous, design_discrete};
use protocol::Pacing;
use protocol::{
    Encoder, InteractionSample, JointId, MotorCommand, SensorSample, Setpoint, SupervisorCommand,
    SystemConfig, TuneRequest, WireMessage,
};
use serde_json::{Value, json};
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh_driver::qos::{declare_publisher, json_encoding, wire_encoding};
use zenoh_driver::{Role, Traffic, publisher_qos};
use zenoh_io::ZenohJointIo;

mod blackbox_writer;
mod cli;
mod replay;
mod zenoh_io;

#[derive(Debug, Parser)]
#[command(
    name = "joint-agent",
    version,
    about = "LQG torque control of one RehabExos joint"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the regulator design (continuous, paper convention, and discrete) as JSON.
    Design(ParamArgs),
    /// Run the joint's control process over Zenoh.
    Run(Box<RunArgs>),
    /// Retune a running agent's regulator (q1, q2, V/W) and print its answer.
    Tune(TuneArgs),
    /// Ask a running agent to dump its black box now; prints where it wrote the file.
    Dump(DumpArgs),
    /// Read black-box files.
    #[command(subcommand)]
    Blackbox(BlackboxCommand),
}

#[derive(Debug, clap::Args)]
struct DumpArgs {
    /// The joint whose agent to ask.
    #[arg(long)]
    joint: protocol::JointId,
    /// How long to wait for the agent's answer.
    #[arg(long, value_name = "MS", default_value_t = 10000)]
    timeout_ms: u64,
    #[command(flatten)]
    zenoh: zenoh_driver::ZenohArgs,
}

#[derive(Debug, Subcommand)]
enum BlackboxCommand {
    /// Print a black-box file (docs/blackbox.md): its header, or every record.
    Show {
        file: std::path::PathBuf,
        /// `header` (JSON), `csv` (one row per record) or `json` (header and records).
        #[arg(long, default_value = "header", value_parser = ["header", "csv", "json"])]
        format: String,
    },
    /// Replay a black-box file through the agent's core and check record == replay bit
    /// for bit (exit status 1 and the first divergence otherwise).
    Replay {
        /// The `.rxbb` file.
        file: std::path::PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct TuneArgs {
    /// The joint whose agent to retune.
    #[arg(long)]
    joint: protocol::JointId,
    /// New LQ weight on (tau_s - tau_s^D)^2.
    #[arg(long, allow_hyphen_values = true)]
    q1: Option<f64>,
    /// New LQ weight on tau_s'^2.
    #[arg(long, allow_hyphen_values = true)]
    q2: Option<f64>,
    /// New V/W (the observer's bandwidth knob, 1/s; W stays the sensor's).
    #[arg(long = "v-over-w", allow_hyphen_values = true)]
    v_over_w: Option<f64>,
    /// How long to wait for the agent's answer.
    #[arg(long, value_name = "MS", default_value_t = 5000)]
    timeout_ms: u64,
    #[command(flatten)]
    zenoh: zenoh_driver::ZenohArgs,
}

fn design(args: &ParamArgs) -> anyhow::Result<()> {
    let r = resolve(args)?;
    let spec = args.law.spec();
    let c = design_continuous(&r.model, &r.tuning, &spec)?;
    let d = design_discrete(&r.model, &r.tuning, &spec, args.period)?;
    let report = DesignReport::new(args.law.name(), &c, &d);
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// Zenoh errors are boxed trait objects; give them the context anyhow would.
fn zenoh_ctx<T>(result: zenoh::Result<T>, what: &str) -> anyhow::Result<T> {
    result.map_err(|e| anyhow!("{what}: {e}"))
}

/// Depth of the setpoint and supervisor-command queues (drained every period).
const CONTROL_QUEUE_DEPTH: usize = 64;

/// Counts of what the shell saw that the core does not.
#[derive(Debug, Default, serde::Serialize)]
struct ShellCounters {
    command_put_errors: u64,
    state_put_errors: u64,
    status_put_errors: u64,
    sensor_decode_errors: u64,
    interaction_decode_errors: u64,
    setpoint_decode_errors: u64,
    command_decode_errors: u64,
    sensor_skipped_newer_queued: u64,
    /// Receive thread: samples more than a period late that a newer one replaced before
    /// they were stepped.
    sensor_skipped_late: u64,
    /// Receive thread: late samples nothing replaced, stepped by the time-keeping visit
    /// (not on arrival, so not in the answer times).
    sensor_stepped_late: u64,
}

/// Samples over which a receive-thread agent takes the quickest arrival as its latency
/// reference ([`LateGate`]): about a second at 1 kHz.
const FRESHNESS_WINDOW_SAMPLES: u32 = 1000;

/// Lockstep: how long the sample after a state report waits for the supervisor's
/// setpoint answering it ([`SetpointAnswer`]); half the plant's default
/// `--lockstep-timeout-ms`, so a supervisor that does not answer costs no plant miss.
const SETPOINT_ANSWER_WAIT: Duration = Duration::from_millis(500);

/// Why the control loop ended without an error.
#[derive(Debug, Clone, Copy)]
enum LoopEnd {
    Signal,
    Duration,
    MaxSamples,
}

impl LoopEnd {
    fn as_str(self) -> &'static str {
        match self {
            LoopEnd::Signal => "on a signal",
            LoopEnd::Duration => "at the end of --duration",
            LoopEnd::MaxSamples => "at --max-samples",
        }
    }
}

/// Everything the control thread owns.
struct ControlLoop {
    core: AgentCore,
    io: ZenohJointIo,
    setpoints: Subscriber<FifoChannelHandler<Sample>>,
    commands: Subscriber<FifoChannelHandler<Sample>>,
    /// The handle sensor, when the joint's shaping reads one.
    interactions: Option<Subscriber<FifoChannelHandler<Sample>>>,
    state_pub: Publisher<'static>,
    status_pub: Publisher<'static>,
    info: Arc<Mutex<String>>,
    stop: Arc<AtomicBool>,
    encoder: Encoder,
    counters: ShellCounters,
    start: Instant,
    state_cadence: StateCadence,
    setpoint_answer: SetpointAnswer,
    status_interval: Duration,
    deadline: Option<Instant>,
    max_samples: Option<u64>,
    /// Set when the loop has reached its end inside a step (`--max-samples`).
    ended: Option<LoopEnd>,
    /// Receive thread only: holds late samples for the time-keeping visit.
    late_gate: Option<LateGate<SensorSample>>,
    /// Accepted retunes from the designer thread.
    candidates: Receiver<Candidate>,
    /// The info after each install, back to the designer (it answers the query).
    installed: SyncSender<Value>,
    /// The black-box recorder (None: `--blackbox-s 0`).
    blackbox: Option<blackbox_writer::Shell>,
    /// Answer time: from the agent's code first seeing a sample (zenoh's callback, or the
    /// return from the sensor queue) to its command's put returning; samples stepped at
    /// once only (a held late one is late by choice).
    answer: protocol::latency::LatencyHistogram,
}

fn decode<T: WireMessage>(sample: &Sample) -> Result<T, protocol::WireError> {
    protocol::decode(&sample.payload().to_bytes())
}

impl ControlLoop {
    fn now_ns(&self) -> u64 {
        u64::try_from(self.start.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }

    /// Black-box hook: records an event the core has just handled.
    fn note(&mut self, now: u64, event: BbEvent, accepted: bool, answered: bool) {
        if let Some(bb) = &mut self.blackbox {
            bb.record(&self.core, now, event, accepted, answered);
        }
    }

    fn send(&mut self, command: &MotorCommand) {
        if self.io.send_command(command).is_err() {
            self.counters.command_put_errors += 1;
        }
    }

    /// Applies every queued supervisor command and setpoint (commands first, so an
    /// e-stop is never delayed behind setpoints).
    fn drain_supervisor(&mut self) {
        while let Ok(Some(sample)) = self.commands.try_recv() {
            match decode::<SupervisorCommand>(&sample) {
                Ok(command) => {
                    let now = self.now_ns();
                    let result = self.core.on_command(&command, now);
                    if let Ok(Some(zero)) = result {
                        self.send(&zero);
                    }
                    let answered = matches!(result, Ok(Some(_)));
                    self.note(now, BbEvent::Command(command), result.is_ok(), answered);
                }
                Err(_) => self.counters.command_decode_errors += 1,
            }
        }
        while let Ok(Some(sample)) = self.setpoints.try_recv() {
            self.take_setpoint(&sample);
        }
    }

    fn take_setpoint(&mut self, sample: &Sample) {
        match decode::<Setpoint>(sample) {
            Ok(setpoint) => {
                let now = self.now_ns();
                // Rejections are counted by the core.
                let accepted = self.core.on_setpoint(&setpoint, now).is_ok();
                self.note(now, BbEvent::Setpoint(setpoint), accepted, false);
            }
            Err(_) => self.counters.setpoint_decode_errors += 1,
        }
    }

    /// Lockstep: before stepping `sample`, waits (at most [`SETPOINT_ANSWER_WAIT`]) for the
    /// supervisor's answer to the last state report, if one is due ([`SetpointAnswer`]).
    fn await_setpoint_answer(&mut self, sample: &SensorSample) {
        if !self.setpoint_answer.is_enabled() || !self.core.is_next_sample(sample) {
            return;
        }
        let held = self.core.setpoint_seq();
        if self.setpoint_answer.should_wait(held) {
            let until = Instant::now() + SETPOINT_ANSWER_WAIT;
            loop {
                let left = until.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                match self.setpoints.recv_timeout(left) {
                    Ok(Some(setpoint)) => {
                        self.take_setpoint(&setpoint);
                        if self.core.setpoint_seq() != held {
                            break;
                        }
                    }
                    Ok(None) | Err(_) => break,
                }
            }
            // An e-stop that came meanwhile applies to this step.
            self.drain_supervisor();
        }
        self.setpoint_answer.on_step(self.core.setpoint_seq());
    }

    /// Hands every queued handle-sensor sample to the core, oldest first (the plant
    /// publishes a tick's before its sensor sample, so after the sensor sample arrived
    /// this tick's is here).
    fn drain_interactions(&mut self) {
        while let Some(sample) = self
            .interactions
            .as_ref()
            .and_then(|subscriber| subscriber.try_recv().ok().flatten())
        {
            match decode::<InteractionSample>(&sample) {
                Ok(interaction) => {
                    let now = self.now_ns();
                    // Rejections are counted by the core.
                    let accepted = self.core.on_interaction(&interaction, now).is_ok();
                    self.note(now, BbEvent::Interaction(interaction), accepted, false);
                }
                Err(_) => self.counters.interaction_decode_errors += 1,
            }
        }
    }

    fn publish_state(&mut self) {
        let state = self.core.next_state_report();
        let ok = match self.encoder.encode(&state) {
            Ok(bytes) => self.state_pub.put(bytes).wait().is_ok(),
            Err(_) => false,
        };
        if !ok {
            self.counters.state_put_errors += 1;
        }
    }

    fn publish_status(&mut self) {
        let status = self.core.status_json().to_string();
        if self.status_pub.put(status).wait().is_err() {
            self.counters.status_put_errors += 1;
        }
        self.refresh_info();
    }

    fn refresh_info(&mut self) -> Value {
        let info = self.core.info_json();
        if let Ok(mut slot) = self.info.lock() {
            *slot = info.to_string();
        }
        info
    }

    /// Between two steps: installs a finished retune, if one is waiting (never blocks).
    fn pick_up_retune(&mut self) {
        if let Ok(candidate) = self.candidates.try_recv() {
            self.core.install(candidate);
            let (now, tuning) = (self.now_ns(), self.core.design_inputs().tuning);
            self.note(now, BbEvent::Retune(tuning), true, false);
            // The info queryable shows the new gains at once.
            let info = self.refresh_info();
            // The designer waits for this to answer; if it gave up, nobody is told.
            let _ = self.installed.try_send(info);
        }
    }

    /// Why the loop should end now, if it should.
    fn should_end(&self) -> Option<LoopEnd> {
        if self.stop.load(Ordering::Relaxed) {
            return Some(LoopEnd::Signal);
        }
        if self.deadline.is_some_and(|d| Instant::now() >= d) {
            return Some(LoopEnd::Duration);
        }
        self.ended
    }

    /// What is picked up between two steps: a retune, the black box's requests, and
    /// every queued supervisor and handle-sensor message.
    fn between_steps(&mut self) {
        self.pick_up_retune();
        if let Some(bb) = &mut self.blackbox {
            bb.service();
        }
        self.drain_supervisor();
        self.drain_interactions();
    }

    /// One delivered sensor sample (or the reason it was rejected): the control step.
    /// `seen`: when the agent's code first saw the sample, for the answer time.
    fn on_sample(&mut self, delivered: Result<SensorSample, IoError>, seen: Option<Instant>) {
        match delivered {
            Ok(sample) => {
                let now = self.now_ns();
                let stepped = self.core.on_sensor(&sample, now);
                if let Ok(command) = stepped {
                    // The command first (latency), then the state of this sample.
                    self.send(&command);
                    if let Some(seen) = seen {
                        self.answer.record_ns(
                            u64::try_from(seen.elapsed().as_nanos()).unwrap_or(u64::MAX),
                        );
                    }
                }
                let ok = stepped.is_ok();
                self.note(now, BbEvent::Sensor(sample), ok, ok);
                if ok && self.state_cadence.on_stepped(sample.tick) {
                    self.publish_state();
                    self.setpoint_answer.on_report(self.core.setpoint_seq());
                }
                if self
                    .max_samples
                    .is_some_and(|max| self.core.counters().samples >= max)
                {
                    self.ended = Some(LoopEnd::MaxSamples);
                }
            }
            Err(e) => {
                self.counters.sensor_decode_errors += 1;
                if e.is_not_finite_sample() {
                    let now = self.now_ns();
                    let zero = self.core.on_sensor_not_finite(now);
                    if let Some(zero) = &zero {
                        self.send(zero);
                    }
                    self.note(now, BbEvent::SensorNotFinite, true, zero.is_some());
                }
            }
        }
    }

    /// The clock's part: deadlines of the core (stale sensor and setpoints, timeouts),
    /// an immediate report of a fault latched without a sample, and the status.
    fn keep_time(&mut self, last_status: &mut Instant) {
        let now = self.now_ns();
        let latched_before = self.core.faults_latched();
        let zero = self.core.on_tick(now);
        if let Some(zero) = &zero {
            self.send(zero);
        }
        self.note(now, BbEvent::Tick, true, zero.is_some());
        // State reports normally follow samples. A fault latched with no sample (the
        // sensor link gone while the supervisor's is up) is reported at once, so the
        // supervisor says why the joint stopped rather than only that it went
        // quiet. Not in lockstep, whose supervisor gate counts one report per tick.
        if self.core.faults_latched() != latched_before
            && self.core.params().timing == Pacing::RealTime
        {
            self.publish_state();
        }
        if last_status.elapsed() >= self.status_interval {
            *last_status = Instant::now();
            self.publish_status();
        }
    }

    /// `--step-on control-thread`: this thread waits on the sensor queue and steps.
    fn run(&mut self, receive_timeout: Duration) -> anyhow::Result<LoopEnd> {
        let mut last_status = Instant::now();
        loop {
            if let Some(end) = self.should_end() {
                return Ok(end);
            }
            self.between_steps();
            match self.io.recv_sensor(receive_timeout) {
                Ok(Some(sample)) => {
                    let seen = Instant::now();
                    // What arrived while waiting applies to this step.
                    self.drain_supervisor();
                    self.drain_interactions();
                    self.await_setpoint_answer(&sample);
                    self.on_sample(Ok(sample), Some(seen));
                    if self.ended.is_some() {
                        continue;
                    }
                }
                Ok(None) => {}
                Err(IoError::Closed(reason)) => {
                    return Err(anyhow!("sensor subscription closed: {reason}"));
                }
                Err(e) => self.on_sample(Err(e), None),
            }
            self.keep_time(&mut last_status);
        }
    }

    /// The control step on zenoh's receive thread (`--step-on receive-thread`).
    fn on_received(&mut self, sample: &Sample) {
        let seen = Instant::now();
        if self.ended.is_some() {
            return;
        }
        // What arrived before this sample applies to its step.
        self.drain_supervisor();
        self.drain_interactions();
        let delivered = ZenohJointIo::decode(sample);
        // Only samples the core would take go through the gate (and move its latency
        // reference): a foreign or replayed one must not.
        let now = self.now_ns();
        if let Ok(sample) = &delivered
            && self.core.is_next_sample(sample)
            && let Some(gate) = &mut self.late_gate
        {
            let (arrival, to_step) = gate.arrive(now, sample.timestamp_ns, *sample);
            let (Arrival::StepNow { replaced } | Arrival::Held { replaced }) = arrival;
            if replaced {
                self.counters.sensor_skipped_late += 1;
            }
            if let Some(sample) = to_step {
                let seen = matches!(arrival, Arrival::StepNow { .. }).then_some(seen);
                self.on_sample(Ok(sample), seen);
            }
            return;
        }
        self.on_sample(delivered, Some(seen));
    }

    /// The time-keeping visit steps a late sample that nothing newer has replaced.
    fn step_late_held(&mut self) {
        if let Some(sample) = self.late_gate.as_mut().and_then(LateGate::visit) {
            self.counters.sensor_stepped_late += 1;
            self.drain_supervisor();
            self.drain_interactions();
            self.on_sample(Ok(sample), None);
        }
    }
}

/// `--step-on receive-thread`: the receive callback steps (under the lock, which only
/// this thread's once-a-period visit can hold), and this thread keeps time.
fn keep_time_beside_callback(
    shared: &Mutex<ControlLoop>,
    period: Duration,
) -> anyhow::Result<LoopEnd> {
    let poisoned = || anyhow!("the control state was poisoned by a panic in the receive callback");
    let mut last_status = Instant::now();
    let mut next = Instant::now() + period;
    loop {
        {
            let mut control = shared.lock().map_err(|_| poisoned())?;
            if let Some(end) = control.should_end() {
                return Ok(end);
            }
            control.between_steps();
            control.step_late_held();
            control.keep_time(&mut last_status);
        }
        let now = Instant::now();
        match next.checked_duration_since(now) {
            Some(wait) => std::thread::sleep(wait),
            // Behind (a stall): no burst of catch-up visits.
            None => next = now,
        }
        next += period;
    }
}

/// After the loop: zero torque, the black box's last file, the final status and the
/// summary line.
fn finish_loop(
    control: &mut ControlLoop,
    joint: JointId,
    result: anyhow::Result<LoopEnd>,
) -> (anyhow::Result<LoopEnd>, Value) {
    // Said at once: a process that then hangs on its way out still tells where its loop
    // ended.
    let samples = control.core.counters().samples;
    match &result {
        Ok(end) => eprintln!(
            "joint-agent {joint}: control loop ended {} after {samples} samples",
            end.as_str()
        ),
        Err(e) => {
            eprintln!("joint-agent {joint}: control loop failed after {samples} samples: {e:#}")
        }
    }
    // Leave the plant with zero torque, not the last command held.
    let now = control.now_ns();
    let zero = control.core.on_exit(now);
    if let Some(zero) = &zero {
        control.send(zero);
    }
    control.note(now, BbEvent::Exit, true, zero.is_some());
    if let Some(bb) = &mut control.blackbox {
        // A dump triggered just before the end is still written.
        bb.finish(Duration::from_secs(2));
    }
    control.publish_status();
    control.counters.sensor_skipped_newer_queued = control.io.skipped();
    let mut line = control.core.summary_json();
    if let Some(map) = line.as_object_mut() {
        map.insert("shell".to_owned(), json!(control.counters));
        map.insert("answer_us".to_owned(), json!(control.answer.summary()));
        if let Some(bb) = &control.blackbox {
            map.insert("blackbox".to_owned(), json!(bb.recorder().counters()));
        }
    }
    (result, line)
}

fn run(args: &RunArgs) -> anyhow::Result<()> {
    args.validate_shell()?;
    let step_on = args.step_on.resolve(args.timing).map_err(|e| anyhow!(e))?;
    let joint = args.joint;
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let joint_name = joint.to_string();
    let mut actuator = config.joint_design_actuator(&joint_name)?;
    if let Some(jl) = args.design_jl_kg_m2 {
        actuator.jl_kg_m2 = protocol::validate::positive("--jl", jl)?;
    }
    let actuator = &actuator;
    let actuator_name = config
        .joints
        .get(&joint_name)
        .map_or("?", |j| j.actuator.as_str());
    let configured_law = match config
        .joints
        .get(&joint_name)
        .and_then(|j| j.law.as_deref())
    {
        Some(name) => Some(
            joint_agent::design::parse_law(name)
                .map_err(|e| anyhow::anyhow!("configuration: joints.{joint_name}.law: {e}"))?,
        ),
        None => None,
    };
    let configured_shaping = config.joints.get(&joint_name).and_then(|j| j.shaping);
    let params = args.params(configured_law, configured_shaping);
    let core = AgentCore::new(actuator, params)?;
    let info = core.info_json();
    let gains = &info["gains_in_force"];
    eprintln!(
        "joint-agent {joint}: actuator {actuator_name} ({}), designed for a {} kg m^2 link, law {}, {} design at {:.0} Hz{}, \
         K = {}, L = {}, k1..k4 = {:.3} {:.3} {:.3} {:.3}, closed-loop spectral radius {:.6}; \
         setpoint {}, shaping {}, timing {}, stepping on the {} thread",
        format!("{:?}", actuator.provenance).to_lowercase(),
        actuator.jl_kg_m2,
        params.law.name(),
        params.design.name(),
        1.0 / params.period_s,
        if params.friction_model {
            " with friction compensation"
        } else {
            ""
        },
        gains["K"],
        gains["L"],
        gains["paper"]["k1"].as_f64().unwrap_or(f64::NAN),
        gains["paper"]["k2"].as_f64().unwrap_or(f64::NAN),
        gains["paper"]["k3"].as_f64().unwrap_or(f64::NAN),
        gains["paper"]["k4"].as_f64().unwrap_or(f64::NAN),
        info["closed_loop_spectral_radius"]
            .as_f64()
            .unwrap_or(f64::NAN),
        info["setpoint_source"],
        info["shaping"],
        params.timing.as_str(),
        match step_on {
            StepOn::ReceiveThread => "receive",
            StepOn::ControlThread | StepOn::Auto => "control",
        },
    );

    let keys = args.zenoh.keys()?;
    let jk = keys.joint(joint);
    let pacing = params.timing;
    args.realtime
        .apply_for(&format!("joint-agent {joint}"))
        .context("--rt-priority")?;
    let session = args
        .zenoh
        .open(Role::Member)
        .context("opening the zenoh session")?;
    // Declared before the sensor subscriber and the liveliness token, so a plant that
    // starts on seeing the agent already sends it the handle sensor's first sample.
    let interactions = if params.shaping.needs_interaction_sensor() {
        Some(zenoh_ctx(
            session
                .declare_subscriber(jk.interaction.clone())
                .with(FifoChannel::new(CONTROL_QUEUE_DEPTH))
                .wait(),
            "subscribing to the handle sensor",
        )?)
    } else {
        None
    };
    let io = match step_on {
        StepOn::ControlThread | StepOn::Auto => zenoh_ctx(
            ZenohJointIo::new(&session, &keys, joint, pacing),
            "declaring the sensor subscriber and command publisher",
        )?,
        // Its sensor subscriber is declared once the loop exists, below.
        StepOn::ReceiveThread => zenoh_ctx(
            ZenohJointIo::without_queue(&session, &keys, joint, pacing),
            "declaring the command publisher",
        )?,
    };
    let setpoints = zenoh_ctx(
        session
            .declare_subscriber(jk.setpoint.clone())
            .with(FifoChannel::new(CONTROL_QUEUE_DEPTH))
            .wait(),
        "subscribing to setpoints",
    )?;
    let commands = zenoh_ctx(
        session
            .declare_subscriber(keys.supervisor_command())
            .with(FifoChannel::new(CONTROL_QUEUE_DEPTH))
            .wait(),
        "subscribing to supervisor commands",
    )?;
    let telemetry = publisher_qos(Traffic::Telemetry, pacing);
    let state_pub = zenoh_ctx(
        declare_publisher(&session, jk.state.clone(), telemetry, wire_encoding()),
        "declaring the state publisher",
    )?;
    let status_pub = zenoh_ctx(
        declare_publisher(&session, jk.status.clone(), telemetry, json_encoding()),
        "declaring the status publisher",
    )?;
    let info_text = Arc::new(Mutex::new(info.to_string()));
    let info_key = jk.info.clone();
    let queryable = {
        let info_text = Arc::clone(&info_text);
        let reply_key = info_key.clone();
        zenoh_ctx(
            session
                .declare_queryable(info_key)
                .callback(move |query| {
                    let text = info_text.lock().map(|t| t.clone()).unwrap_or_default();
                    // Reply on the concrete key so replies of several agents stay apart.
                    // A failed reply only affects the tool that asked.
                    let _ = query
                        .reply(reply_key.clone(), text)
                        .encoding(json_encoding())
                        .wait();
                })
                .wait(),
            "declaring the info queryable",
        )?
    };

    let tune_queryable = zenoh_ctx(
        session
            .declare_queryable(jk.tune.clone())
            .with(FifoChannel::new(16))
            .wait(),
        "declaring the tune queryable",
    )?;
    let (candidate_tx, candidate_rx) = sync_channel::<Candidate>(1);
    let (installed_tx, installed_rx) = sync_channel::<Value>(1);
    let control_done = Arc::new(AtomicBool::new(false));
    let designer = {
        let mut designer = Designer {
            joint,
            reply_key: jk.tune.clone(),
            in_force: *core.design_inputs(),
            in_force_info: core.info_json(),
            rules: params.tune_rules(),
            candidates: candidate_tx,
            installed: installed_rx,
            done: Arc::clone(&control_done),
        };
        std::thread::Builder::new()
            .name(format!("designer-{joint}"))
            .spawn(move || designer.run(&tune_queryable))
            .context("starting the designer thread")?
    };

    let (blackbox, bb_writer) = start_blackbox(
        args,
        &session,
        &keys,
        joint,
        actuator,
        &params,
        Arc::clone(&control_done),
    )?;

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    // A lockstep run that ends at its last sample keeps its token until the plant has
    // ended (`zenoh_driver::session::token_gone_within`), so the last command is not taken
    // for a miss.
    let plant_alive = if pacing == protocol::Pacing::Lockstep && args.max_samples.is_some() {
        Some(zenoh_ctx(
            session
                .liveliness()
                .declare_subscriber(keys.alive_plant())
                .with(FifoChannel::new(16))
                .wait(),
            "subscribing to the plant's liveliness",
        )?)
    } else {
        None
    };
    let stop_linger = Arc::clone(&stop);

    let start = Instant::now();
    let control = ControlLoop {
        core,
        io,
        interactions,
        setpoints,
        commands,
        state_pub,
        status_pub,
        info: info_text,
        stop,
        encoder: Encoder::new(),
        counters: ShellCounters::default(),
        start,
        state_cadence: StateCadence::new(params.timing, args.state_every),
        setpoint_answer: SetpointAnswer::new(
            params.timing == Pacing::Lockstep
                && params.setpoint == joint_agent::agent::SetpointSource::Supervisor,
        ),
        status_interval: Duration::from_secs_f64(1.0 / args.status_hz),
        deadline: args.duration.map(|s| start + Duration::from_secs_f64(s)),
        max_samples: args.max_samples,
        ended: None,
        late_gate: (step_on == StepOn::ReceiveThread).then(|| {
            let period_ns = (params.period_s * 1e9).round() as u64;
            LateGate::new(FRESHNESS_WINDOW_SAMPLES, period_ns)
        }),
        candidates: candidate_rx,
        installed: installed_tx,
        blackbox,
        answer: protocol::latency::LatencyHistogram::new(),
    };
    // One period at most, so deadlines are checked every period even with no samples.
    let receive_timeout = Duration::from_secs_f64(params.period_s.clamp(1e-4, 1e-2));
    let summary = args.summary;
    let thread = std::thread::Builder::new().name(format!("control-{joint}"));
    let (spawned, token) = match step_on {
        StepOn::ControlThread | StepOn::Auto => {
            let mut control = control;
            // Announce ourselves only once every subscriber is in place: the plant starts
            // its lockstep ticks when it sees the token, and must not publish tick 0 into
            // the void.
            let token = zenoh_ctx(
                session.liveliness().declare_token(jk.alive.clone()).wait(),
                "declaring the liveliness token",
            )?;
            let spawned = thread.spawn(move || {
                let result = control.run(receive_timeout);
                finish_loop(&mut control, joint, result)
            });
            (spawned, token)
        }
        StepOn::ReceiveThread => {
            let shared = Arc::new(Mutex::new(control));
            let sensor = {
                let shared = Arc::clone(&shared);
                zenoh_ctx(
                    ZenohJointIo::declare_sensor_callback(&session, &keys, joint, move |s| {
                        // Poisoned: the time-keeping thread reports it and ends the loop.
                        if let Ok(mut control) = shared.lock() {
                            control.on_received(&s);
                        }
                    }),
                    "declaring the sensor subscriber",
                )?
            };
            let token = zenoh_ctx(
                session.liveliness().declare_token(jk.alive.clone()).wait(),
                "declaring the liveliness token",
            )?;
            let period = Duration::from_secs_f64(params.period_s);
            let spawned = thread.spawn(move || {
                let result = keep_time_beside_callback(&shared, period);
                // No step after this: the exit's zero command is the last one.
                let _ = sensor.undeclare().wait();
                let mut control = match shared.lock() {
                    Ok(control) => control,
                    Err(poisoned) => poisoned.into_inner(),
                };
                finish_loop(&mut control, joint, result)
            });
            (spawned, token)
        }
    };
    let handle = spawned.context("starting the control thread")?;
    let joined = handle.join();
    control_done.store(true, Ordering::Relaxed);
    let (result, line) = joined.map_err(|_| anyhow!("the control thread panicked"))?;
    if let (Ok(LoopEnd::MaxSamples), Some(alive)) = (&result, &plant_alive) {
        let linger = Duration::from_millis(args.lockstep_timeout_ms);
        if !zenoh_driver::session::token_gone_within(
            alive,
            &keys.alive_plant(),
            linger,
            &stop_linger,
        ) {
            eprintln!(
                "joint-agent {joint}: the plant's token was still there {} ms after the last sample",
                args.lockstep_timeout_ms
            );
        }
    }
    if designer.join().is_err() {
        eprintln!("joint-agent {joint}: the designer thread panicked");
    }
    if let Some(w) = bb_writer {
        // The control thread dropped its sender: the writer finishes the last file.
        if w.writer.thread.join().is_err() {
            eprintln!("joint-agent {joint}: the black-box writer thread panicked");
        }
        if w.query_thread.join().is_err() {
            eprintln!("joint-agent {joint}: the black-box query thread panicked");
        }
    }
    // The token goes first, so the supervisor sees this agent gone at once.
    let _ = token.undeclare().wait();
    let _ = queryable.undeclare().wait();
    let _ = session.close().wait();
    if summary {
        println!("{line}");
    }
    result.map(|_| ())
}

/// The designer thread: answers tune queries, designs off the control thread.
struct Designer {
    joint: JointId,
    reply_key: String,
    /// What the regulator in force was designed from (as the designer last installed it).
    in_force: DesignInputs,
    in_force_info: Value,
    rules: TuneRules,
    candidates: SyncSender<Candidate>,
    installed: Receiver<Value>,
    done: Arc<AtomicBool>,
}

/// How long the designer waits for the control thread to install a candidate: it picks
/// one up every period, so this only runs out if the control loop has stopped.
const INSTALL_TIMEOUT: Duration = Duration::from_secs(2);

impl Designer {
    fn run(&mut self, queryable: &Queryable<FifoChannelHandler<Query>>) {
        while !self.done.load(Ordering::Relaxed) {
            match queryable.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(query)) => {
                    let answer = self.answer(&query);
                    // A failed reply only affects the tool that asked.
                    let _ = query
                        .reply(self.reply_key.clone(), answer.to_string())
                        .encoding(json_encoding())
                        .wait();
                }
                Ok(None) => {}
                Err(_) => return,
            }
        }
    }

    fn refused(&self, reason: String) -> Value {
        eprintln!("joint-agent {}: retune refused: {reason}", self.joint);
        json!({
            "accepted": false,
            "reason": reason,
            "joint": self.joint,
            "gains_in_force": self.in_force_info["gains_in_force"],
            "tuning": self.in_force_info["tuning"],
        })
    }

    fn answer(&mut self, query: &Query) -> Value {
        let request = match query
            .payload()
            .map(|p| protocol::decode::<TuneRequest>(&p.to_bytes()))
        {
            None => return self.refused("the query carries no TuneRequest payload".into()),
            Some(Err(e)) => return self.refused(format!("malformed request: {e}")),
            Some(Ok(request)) => request,
        };
        if request.joint != self.joint {
            return self.refused(format!(
                "request for joint {}, this agent is {}",
                request.joint, self.joint
            ));
        }
        let started = Instant::now();
        let candidate = match design_candidate(
            &self.in_force,
            &TuneChange::from_request(&request),
            &self.rules,
        ) {
            Ok(c) => c,
            Err(e) => return self.refused(e.to_string()),
        };
        let design_us = started.elapsed().as_secs_f64() * 1e6;
        let inputs = candidate.inputs;
        match self.candidates.try_send(candidate) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                return self.refused("another retune is being installed".into());
            }
            Err(TrySendError::Disconnected(_)) => {
                return self.refused("the control loop has stopped".into());
            }
        }
        match self.installed.recv_timeout(INSTALL_TIMEOUT) {
            Ok(info) => {
                self.in_force = inputs;
                self.in_force_info = info;
                let tuning = &self.in_force_info["tuning"];
                eprintln!(
                    "joint-agent {}: retuned (q1 {}, q2 {}, V/W {}) after tick {}, k1..k4 = {}, designed in {design_us:.0} us",
                    self.joint,
                    tuning["q1"],
                    tuning["q2"],
                    tuning["v_over_w_per_s"],
                    tuning["retuned_after_tick"],
                    self.in_force_info["gains_in_force"]["paper"],
                );
                json!({
                    "accepted": true,
                    "reason": null,
                    "joint": self.joint,
                    "gains_in_force": self.in_force_info["gains_in_force"],
                    "tuning": self.in_force_info["tuning"],
                    "closed_loop_spectral_radius": self.in_force_info["closed_loop_spectral_radius"],
                    "design_us": design_us,
                })
            }
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                self.refused("the control loop did not pick the design up (is it stopping?)".into())
            }
        }
    }
}

/// `joint-agent tune`: sends one TuneRequest and prints the agent's answer.
fn tune(args: &TuneArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let request = TuneRequest {
        seq: 1,
        timestamp_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        joint: args.joint,
        q1: args.q1,
        q2: args.q2,
        v_over_w: args.v_over_w,
    };
    if !request.changes_anything() {
        bail!("nothing to change: give --q1, --q2 or --v-over-w");
    }
    // The same checks the agent makes, so a typo fails here, naming the flag.
    let bytes = protocol::encode(&request).context("the request")?;
    let key = keys.tune(args.joint);
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let timeout = Duration::from_millis(args.timeout_ms);
    let answer = zenoh_driver::session::ask_json(
        &session,
        &key,
        Some(&bytes),
        timeout,
        Duration::from_millis(3000),
        "agent",
    );
    let _ = session.close().wait();
    let answer = answer.map_err(|e| match e {
        zenoh_driver::session::AskError::NoAnswer { .. } => anyhow!(
            "{e}: is `joint-agent run --joint {}` running, with the same --prefix and endpoints?",
            args.joint
        ),
        e => e.into(),
    })?;
    println!("{answer}");
    if answer["accepted"] == json!(true) {
        Ok(())
    } else {
        bail!(
            "retune refused: {}",
            answer["reason"].as_str().unwrap_or("no reason given")
        )
    }
}

/// The black box's threads, joined at exit.
struct BlackboxThreads {
    writer: blackbox_writer::Writer,
    query_thread: std::thread::JoinHandle<()>,
}

/// Starts the recorder, its writer thread and the `<joint>/blackbox` queryable.
fn start_blackbox(
    args: &RunArgs,
    session: &zenoh::Session,
    keys: &protocol::Keys,
    joint: JointId,
    actuator: &protocol::ActuatorConfig,
    params: &joint_agent::AgentParams,
    done: Arc<AtomicBool>,
) -> anyhow::Result<(Option<blackbox_writer::Shell>, Option<BlackboxThreads>)> {
    let identity = blackbox::format::Identity {
        joint,
        agent_version: env!("CARGO_PKG_VERSION").to_owned(),
        actuator: actuator.clone(),
        params: blackbox::format::ReplayParams::of(params),
        capacity_records: 0,
        trigger_faults: Vec::new(),
    };
    let Some((shell, writer)) =
        blackbox_writer::start(&args.blackbox, 1.0 / params.period_s, identity)
            .context("starting the black box")?
    else {
        eprintln!("joint-agent {joint}: black box off (--blackbox-s 0)");
        return Ok((None, None));
    };
    let r = shell.recorder();
    eprintln!(
        "joint-agent {joint}: black box: {} records ({} s at {:.0} Hz, {} per period), {:.1} MiB, dumps to {}",
        r.capacity(),
        args.blackbox.window_s,
        1.0 / params.period_s,
        blackbox::RECORDS_PER_PERIOD,
        r.memory_bytes() as f64 / (1024.0 * 1024.0),
        args.blackbox.dir().display()
    );
    let key = keys.blackbox(joint);
    let queryable = zenoh_ctx(
        session
            .declare_queryable(key.clone())
            .with(FifoChannel::new(4))
            .wait(),
        "declaring the blackbox queryable",
    )?;
    let requests = Arc::clone(&writer.requests);
    let outcomes = writer.request_outcomes;
    let writer = blackbox_writer::Writer {
        request_outcomes: sync_channel(1).1,
        ..writer
    };
    let query_thread = std::thread::Builder::new()
        .name(format!("blackbox-query-{joint}"))
        .spawn(move || {
            while !done.load(Ordering::Relaxed) {
                match queryable.recv_timeout(Duration::from_millis(100)) {
                    Ok(Some(query)) => {
                        requests.fetch_add(1, Ordering::Relaxed);
                        let answer =
                            blackbox_writer::wait_outcome(&outcomes, Duration::from_secs(5));
                        // A failed reply only affects the tool that asked.
                        let _ = query
                            .reply(key.clone(), answer.to_string())
                            .encoding(json_encoding())
                            .wait();
                    }
                    Ok(None) => {}
                    Err(_) => return,
                }
            }
        })
        .context("starting the black-box query thread")?;
    Ok((
        Some(shell),
        Some(BlackboxThreads {
            writer,
            query_thread,
        }),
    ))
}

/// `joint-agent dump`: asks a running agent for a black-box dump.
fn dump(args: &DumpArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let key = keys.blackbox(args.joint);
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let answer = zenoh_driver::session::ask_json(
        &session,
        &key,
        None,
        Duration::from_millis(args.timeout_ms),
        Duration::from_millis(3000),
        "agent",
    );
    let _ = session.close().wait();
    let answer = answer.map_err(|e| match e {
        zenoh_driver::session::AskError::NoAnswer { .. } => anyhow!(
            "{e}: is `joint-agent run --joint {}` running (with its black box on), with the same --prefix and endpoints?",
            args.joint
        ),
        e => e.into(),
    })?;
    println!("{answer}");
    match answer["error"].as_str() {
        Some(error) => bail!("dump failed: {error}"),
        None => Ok(()),
    }
}

/// `joint-agent blackbox show`.
fn show(file: &std::path::Path, format: &str) -> anyhow::Result<()> {
    let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let decoded =
        blackbox::format::decode(&bytes).with_context(|| format!("decoding {}", file.display()))?;
    match format {
        "csv" => print!("{}", blackbox::show::csv(&decoded)),
        "json" => println!("{}", blackbox::show::json(&decoded)),
        _ => println!(
            "{}",
            serde_json::to_string_pretty(&blackbox::show::header_json(&decoded))?
        ),
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Design(args) => design(args),
        Command::Run(args) => run(args),
        Command::Tune(args) => tune(args),
        Command::Dump(args) => dump(args),
        Command::Blackbox(BlackboxCommand::Show { file, format }) => show(file, format),
        Command::Blackbox(BlackboxCommand::Replay { file }) => replay::run(file),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One line: what went wrong and why, for scripts and people alike.
            eprintln!("joint-agent: {err:#}");
            ExitCode::FAILURE
        }
    }
}
