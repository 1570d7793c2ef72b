//! How the process drives its node: [`Control`] owns the [`AgentNode`] and its Zenoh
//! ends, and runs it either on the control thread, which waits on the sensor queue and
//! steps ([`Control::run`]), or beside zenoh's receive callback, which steps on arrival
//! ([`Control::on_received`]) while the control thread keeps time once a period
//! ([`keep_time_beside_callback`]). Between two steps it hands the node what is queued
//! (supervisor commands first, then setpoints, then handle-sensor samples), a finished
//! retune and the black box's hand-off. [`finish_loop`] ends the run.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::anyhow;
use joint_agent::node::{AgentNode, COMMAND, End, STATE, STATUS};
use joint_agent::retune::Candidate;
use protocol::status::agent::AgentInfo;
use protocol::{JointId, SensorSample, WireError};
use serde_json::{Value, json};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

use crate::blackbox_writer;
use crate::zenoh_io::{self, SensorQueue, ZenohOutbox};

/// Lockstep: how long the sample after a state report waits for the supervisor's
/// setpoint answering it (`joint_agent::cadence::SetpointAnswer`); half the plant's
/// default `--lockstep-timeout-ms`, so a supervisor that does not answer costs no miss.
const SETPOINT_ANSWER_WAIT: Duration = Duration::from_millis(500);

pub fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// Why the control loop ended without an error.
#[derive(Debug, Clone, Copy)]
pub enum LoopEnd {
    Signal,
    Node(End),
}

impl LoopEnd {
    pub fn as_str(self) -> &'static str {
        match self {
            LoopEnd::Signal => "on a signal",
            LoopEnd::Node(End::Duration) => "at the end of --duration",
            LoopEnd::Node(End::MaxSamples) => "at --max-samples",
        }
    }
}

/// Everything the control thread owns: the node and its Zenoh ends.
pub struct Control {
    pub node: AgentNode,
    pub out: ZenohOutbox,
    /// The sensor queue (`--step-on control-thread`; None: the receive callback steps).
    pub sensors: Option<SensorQueue>,
    pub setpoints: Subscriber<FifoChannelHandler<Sample>>,
    pub commands: Subscriber<FifoChannelHandler<Sample>>,
    /// The handle sensor, when the joint's shaping reads one.
    pub interactions: Option<Subscriber<FifoChannelHandler<Sample>>>,
    pub info: Arc<Mutex<String>>,
    pub stop: Arc<AtomicBool>,
    pub start: Instant,
    /// Accepted retunes from the designer thread, and the info after each install back.
    pub candidates: Receiver<Candidate>,
    pub installed: SyncSender<AgentInfo>,
    /// The black box's hand-off to its writer (None: `--blackbox-s 0`).
    pub blackbox: Option<blackbox_writer::Shell>,
    /// Answer time: from the agent's code first seeing a sample (zenoh's callback, or the
    /// return from the sensor queue) to its command's put returning; samples stepped at
    /// once only (a held late one is late by choice).
    pub answer: protocol::latency::LatencyHistogram,
}

impl Control {
    fn now_ns(&self) -> u64 {
        nanos(self.start.elapsed())
    }

    /// Hands the node every queued supervisor command and setpoint (commands first, so
    /// an e-stop is never delayed behind setpoints).
    fn drain_supervisor(&mut self) {
        while let Ok(Some(sample)) = self.commands.try_recv() {
            let now = self.now_ns();
            let payload = sample.payload().to_bytes();
            self.node.on_command_payload(now, &payload, &mut self.out);
        }
        while let Ok(Some(sample)) = self.setpoints.try_recv() {
            let now = self.now_ns();
            self.node
                .on_setpoint_payload(now, &sample.payload().to_bytes());
        }
    }

    /// [`Self::drain_supervisor`], then every queued handle-sensor sample, oldest first
    /// (the plant publishes a tick's before its sensor sample).
    fn drain(&mut self) {
        self.drain_supervisor();
        while let Some(sample) = self
            .interactions
            .as_ref()
            .and_then(|subscriber| subscriber.try_recv().ok().flatten())
        {
            let now = self.now_ns();
            self.node
                .on_interaction_payload(now, &sample.payload().to_bytes());
        }
    }

    /// Lockstep: before stepping `sample`, waits (at most [`SETPOINT_ANSWER_WAIT`]) for the
    /// supervisor's answer to the last state report, if the node awaits one.
    fn await_setpoint_answer(&mut self, sample: &SensorSample) {
        if !self.node.awaits_setpoint_answer(sample) {
            return;
        }
        let held = self.node.setpoint_seq();
        let until = Instant::now() + SETPOINT_ANSWER_WAIT;
        while let Some(left) = until.checked_duration_since(Instant::now())
            && !left.is_zero()
            && let Ok(Some(setpoint)) = self.setpoints.recv_timeout(left)
        {
            let now = self.now_ns();
            self.node
                .on_setpoint_payload(now, &setpoint.payload().to_bytes());
            if self.node.setpoint_seq() != held {
                break;
            }
        }
        // An e-stop that came meanwhile applies to this step.
        self.drain_supervisor();
    }

    /// The control step on one delivered sample; `seen`: when the agent's code first saw
    /// it, for the answer time.
    fn step(&mut self, delivered: Result<SensorSample, WireError>, seen: Option<Instant>) {
        let now = self.now_ns();
        self.out.start_answer();
        let answered = self.node.on_sensor(now, delivered, &mut self.out);
        if answered && let (Some(seen), Some(put)) = (seen, self.out.command_put_at()) {
            self.answer
                .record_ns(nanos(put.saturating_duration_since(seen)));
        }
    }

    /// Copies a refreshed info to where the info queryable reads it.
    fn publish_info(&mut self) {
        if let Some(text) = self.node.take_refreshed_info()
            && let Ok(mut slot) = self.info.lock()
        {
            text.clone_into(&mut slot);
        }
    }

    fn should_end(&mut self) -> Option<LoopEnd> {
        if self.stop.load(Ordering::Relaxed) {
            return Some(LoopEnd::Signal);
        }
        let now = self.now_ns();
        self.node.check_end(now).map(LoopEnd::Node)
    }

    /// What is picked up between two steps: a retune (installed without blocking), the
    /// black box's hand-off, and every queued supervisor and handle-sensor message.
    fn between_steps(&mut self) {
        if let Ok(candidate) = self.candidates.try_recv() {
            let now = self.now_ns();
            let info = self.node.install(now, candidate);
            self.publish_info();
            // The designer waits for this to answer; if it gave up, nobody is told.
            let _ = self.installed.try_send(info);
        }
        if let (Some(bb), Some(recorder)) = (&mut self.blackbox, self.node.recorder_mut()) {
            bb.service(recorder);
        }
        self.drain();
    }

    fn keep_time(&mut self) {
        let now = self.now_ns();
        self.node.keep_time(now, &mut self.out);
        self.publish_info();
    }

    /// `--step-on control-thread`: this thread waits on the sensor queue and steps.
    pub fn run(&mut self, receive_timeout: Duration) -> anyhow::Result<LoopEnd> {
        loop {
            if let Some(end) = self.should_end() {
                return Ok(end);
            }
            self.between_steps();
            let received = match &mut self.sensors {
                Some(queue) => queue.recv(receive_timeout),
                None => Err("no sensor queue".to_owned()),
            };
            match received {
                Ok(Some(Ok(sample))) => {
                    let seen = Instant::now();
                    // What arrived while waiting applies to this step.
                    self.drain();
                    self.await_setpoint_answer(&sample);
                    self.step(Ok(sample), Some(seen));
                    if self.node.end().is_some() {
                        continue;
                    }
                }
                Ok(Some(Err(e))) => self.step(Err(e), None),
                Ok(None) => {}
                Err(reason) => return Err(anyhow!("sensor subscription closed: {reason}")),
            }
            self.keep_time();
        }
    }

    /// The control step on zenoh's receive thread (`--step-on receive-thread`).
    pub fn on_received(&mut self, sample: &Sample) {
        let seen = Instant::now();
        if self.node.end().is_some() {
            return;
        }
        // What arrived before this sample applies to its step.
        self.drain();
        self.step(zenoh_io::decode(sample), Some(seen));
    }

    /// The receive-thread agent's once-a-period visit.
    fn visit(&mut self) {
        self.between_steps();
        if self.node.holds_late_sample() {
            self.drain();
            let now = self.now_ns();
            self.node.step_late_held(now, &mut self.out);
        }
        self.keep_time();
    }
}

/// `--step-on receive-thread`: the receive callback steps (under the lock, which only
/// this thread's once-a-period visit can hold), and this thread keeps time.
pub fn keep_time_beside_callback(
    shared: &Mutex<Control>,
    period: Duration,
) -> anyhow::Result<LoopEnd> {
    let poisoned = || anyhow!("the control state was poisoned by a panic in the receive callback");
    let mut next = Instant::now() + period;
    loop {
        {
            let mut control = shared.lock().map_err(|_| poisoned())?;
            if let Some(end) = control.should_end() {
                return Ok(end);
            }
            control.visit();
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

/// Counts of what the process saw, for the summary line.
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
    sensor_skipped_late: u64,
    sensor_stepped_late: u64,
}

/// After the loop: zero torque, the black box's last file, the final status and the
/// summary line.
pub fn finish_loop(
    control: &mut Control,
    joint: JointId,
    result: anyhow::Result<LoopEnd>,
) -> (anyhow::Result<LoopEnd>, Value) {
    // Said at once: a process that then hangs on its way out still tells where its loop
    // ended.
    let samples = control.node.core().counters().samples;
    match &result {
        Ok(end) => eprintln!(
            "joint-agent {joint}: control loop ended {} after {samples} samples",
            end.as_str()
        ),
        Err(e) => {
            eprintln!("joint-agent {joint}: control loop failed after {samples} samples: {e:#}")
        }
    }
    let now = control.now_ns();
    control.node.on_exit(now, &mut control.out);
    if let (Some(bb), Some(recorder)) = (&mut control.blackbox, control.node.recorder_mut()) {
        // A dump triggered just before the end is still written.
        bb.finish(recorder, Duration::from_secs(2));
    }
    control.node.publish_status(&mut control.out);
    control.publish_info();
    let (node, out) = (control.node.counters(), &control.out);
    let shell = ShellCounters {
        command_put_errors: out.put_errors(COMMAND) + node.command_encode_errors,
        state_put_errors: out.put_errors(STATE) + node.state_encode_errors,
        status_put_errors: out.put_errors(STATUS) + node.status_encode_errors,
        sensor_decode_errors: node.decode_errors.sensor,
        interaction_decode_errors: node.decode_errors.interaction,
        setpoint_decode_errors: node.decode_errors.setpoint,
        command_decode_errors: node.decode_errors.command,
        sensor_skipped_newer_queued: control.sensors.as_ref().map_or(0, SensorQueue::skipped),
        sensor_skipped_late: node.sensor_skipped_late,
        sensor_stepped_late: node.sensor_stepped_late,
    };
    let mut line = control.node.core().summary_json();
    if let Some(map) = line.as_object_mut() {
        map.insert("shell".to_owned(), json!(shell));
        map.insert("answer_us".to_owned(), json!(control.answer.summary()));
        if let Some(recorder) = control.node.recorder() {
            map.insert("blackbox".to_owned(), json!(recorder.counters()));
        }
    }
    (result, line)
}
