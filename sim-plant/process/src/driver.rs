//! The loop that runs the plant's node on Zenoh: it declares what the node asks for
//! ([`protocol::node::Node::declarations`]), with the QoS of each publication's traffic,
//! hands zenoh's callbacks over to the main thread, and feeds the node its inputs and
//! wake-ups on the process's clock. Real-time deadlines are slept to a margin and then
//! spun ([`SpinMargin`]); other waits are taken in slices, so a signal is seen.
//!
//! Threads: the main thread owns the node; zenoh's threads run the callbacks, which only
//! timestamp and queue (bounded, never blocking: a full queue drops and counts), and
//! answer the info queryable from a snapshot the loop refreshes, off the loop.

use std::fs::File;
use std::io::BufWriter;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use protocol::Pacing;
use protocol::node::{
    Input, Node, Outbox, PayloadEncoding, PublicationId, QueryId, SubscriptionId,
};
use sim_plant::{PlantNode, RunSummary, SpinMargin, TraceWriter};
use zenoh::Wait;
use zenoh::pubsub::Publisher;
use zenoh::sample::{Sample, SampleKind};
use zenoh_driver::publisher_qos;
use zenoh_driver::qos::{declare_publisher, json_encoding, wire_encoding};

/// Messages the receive callbacks may queue ahead of the loop. Four joints at 1 kHz fill
/// it in a second: only a loop that has stopped reading gets there, and then the newest
/// are dropped and counted rather than blocking zenoh's receive thread.
const COMMAND_QUEUE_LEN: usize = 4096;

/// Liveliness changes queued ahead of the loop: a few per process and run; apart from the
/// commands so that a backlog of commands never drops a token's coming or going.
const TOKEN_QUEUE_LEN: usize = 1024;

/// Longest single wait of the loop (outside the real-time spin), so that a signal or a
/// status refresh is never held up by a long `--lockstep-timeout-ms`.
const WAIT_SLICE: Duration = Duration::from_millis(50);

/// Bound on closing the zenoh session (close can hang under packet loss, zenoh #2675).
const CLOSE_TIMEOUT: Duration = Duration::from_secs(2);

/// The process's clock: nanoseconds since start on the monotonic clock. Every timestamp
/// the plant sends is on it, and agents echo it back, so latency needs no clock sync.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    pub epoch: Instant,
}

impl Clock {
    pub fn now_ns(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
}

/// A message from a subscriber, stamped on arrival (the loop latency is measured there).
struct Incoming {
    subscription: SubscriptionId,
    received_ns: u64,
    sample: Sample,
}

/// Closes the session with a bound: close runs on a thread that we stop waiting for after
/// [`CLOSE_TIMEOUT`], in case it hangs (zenoh #2675; zenoh's own close timeout, 10 s, is
/// only settable with its unstable features). Returning from `main` then ends the process.
pub fn close_session(session: zenoh::Session) {
    let (done_tx, done_rx) = mpsc::sync_channel(1);
    let spawned = std::thread::Builder::new()
        .name(String::from("zenoh-close"))
        .spawn(move || {
            let result = session.close().wait();
            // The receiver may have given up already; nothing to do then.
            let _ = done_tx.send(result.map_err(|e| e.to_string()));
        });
    match spawned {
        Ok(_) => match done_rx.recv_timeout(CLOSE_TIMEOUT) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => eprintln!("sim-plant: warning: closing the zenoh session: {e}"),
            Err(_) => eprintln!("sim-plant: warning: the zenoh session did not close in time"),
        },
        Err(e) => eprintln!("sim-plant: warning: cannot start the close thread: {e}"),
    }
}

/// Publishes what the node sends. A failed put of a sample or of the truth ends the run
/// (kept until the loop looks); a failed status put is only worth a warning.
struct ZenohOutbox {
    publishers: Vec<Publisher<'static>>,
    status: PublicationId,
    error: Option<anyhow::Error>,
}

impl Outbox for ZenohOutbox {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        let Some(publisher) = self.publishers.get(publication.0) else {
            return;
        };
        if let Err(e) = publisher.put(payload).wait() {
            if publication == self.status {
                eprintln!("sim-plant: warning: publishing the status: {e}");
            } else if self.error.is_none() {
                self.error = Some(anyhow!("publishing on {}: {e}", publisher.key_expr()));
            }
        }
    }

    // The info queryable answers from a snapshot on zenoh's thread, off the loop.
    fn reply(&mut self, _query: QueryId, _payload: &[u8]) {}
}

/// The loop around the node, and everything zenoh keeps declared for the run.
pub struct Driver {
    node: PlantNode,
    out: ZenohOutbox,
    clock: Clock,
    messages: Receiver<Incoming>,
    tokens: Receiver<(String, bool)>,
    queue_overflow: Arc<AtomicU64>,
    info: Arc<Mutex<String>>,
    info_generation: u64,
    trace: Option<TraceWriter<BufWriter<File>>>,
    spin: SpinMargin,
    // Held so that zenoh keeps them declared for the whole run.
    _token: Option<zenoh::liveliness::LivelinessToken>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

impl Driver {
    pub fn new(
        session: &zenoh::Session,
        node: PlantNode,
        pacing: Pacing,
        supervisor_command: String,
        clock: Clock,
        trace: Option<TraceWriter<BufWriter<File>>>,
    ) -> Result<Self> {
        let declarations = node.declarations();
        let zenoh_err = |what: String| move |e: zenoh::Error| anyhow!("{what}: {e}");
        let mut publishers = Vec::with_capacity(declarations.publications.len());
        for publication in &declarations.publications {
            let encoding = match publication.encoding {
                PayloadEncoding::Wire => wire_encoding(),
                PayloadEncoding::Json => json_encoding(),
            };
            let key = publication.key.clone();
            let qos = publisher_qos(publication.traffic, pacing);
            publishers.push(
                declare_publisher(session, key.clone(), qos, encoding)
                    .map_err(zenoh_err(format!("declaring the publisher {key}")))?,
            );
        }

        let (tx, messages) = mpsc::sync_channel(COMMAND_QUEUE_LEN);
        let queue_overflow = Arc::new(AtomicU64::new(0));
        let mut subscribers = Vec::new();
        for (i, key) in declarations.subscriptions.iter().enumerate() {
            let callback = message_callback(
                SubscriptionId(i),
                supervisor_command.clone(),
                clock,
                tx.clone(),
                Arc::clone(&queue_overflow),
            );
            subscribers.push(
                session
                    .declare_subscriber(key.clone())
                    .callback(callback)
                    .wait()
                    .map_err(zenoh_err(format!("subscribing {key}")))?,
            );
        }
        let (token_tx, tokens) = mpsc::sync_channel(TOKEN_QUEUE_LEN);
        for key in &declarations.watched_tokens {
            let token_tx: SyncSender<(String, bool)> = token_tx.clone();
            subscribers.push(
                session
                    .liveliness()
                    .declare_subscriber(key.clone())
                    // Tokens declared before this subscriber are reported too.
                    .history(true)
                    .callback(move |sample: Sample| {
                        let alive = sample.kind() == SampleKind::Put;
                        let key = sample.key_expr().as_str().to_owned();
                        if token_tx.try_send((key, alive)).is_err() {
                            eprintln!("sim-plant: warning: liveliness change dropped (queue full)");
                        }
                    })
                    .wait()
                    .map_err(zenoh_err(format!("subscribing to liveliness {key}")))?,
            );
        }

        let info = Arc::new(Mutex::new(String::from("{}")));
        let mut queryables = Vec::new();
        for key in &declarations.queryables {
            let info = Arc::clone(&info);
            let reply_key = key.clone();
            queryables.push(
                session
                    .declare_queryable(key.clone())
                    .callback(move |query| {
                        let json = info.lock().map(|s| s.clone()).unwrap_or_default();
                        // Reply on the concrete key, not on the query's wildcard (replies
                        // on the wildcard would collapse with other queryables' into one),
                        // with JSON encoding so the REST plugin shows text.
                        if let Err(e) = query
                            .reply(reply_key.as_str(), json)
                            .encoding(json_encoding())
                            .wait()
                        {
                            eprintln!("sim-plant: warning: answering {reply_key}: {e}");
                        }
                    })
                    .wait()
                    .map_err(zenoh_err(format!("declaring the queryable {key}")))?,
            );
        }
        let token = match &declarations.token {
            Some(key) => Some(
                session
                    .liveliness()
                    .declare_token(key.clone())
                    .wait()
                    .map_err(zenoh_err(format!("declaring the liveliness token {key}")))?,
            ),
            None => None,
        };
        let status = node.publications().status;
        Ok(Self {
            node,
            out: ZenohOutbox {
                publishers,
                status,
                error: None,
            },
            clock,
            messages,
            tokens,
            queue_overflow,
            info,
            info_generation: 0,
            trace,
            spin: SpinMargin::with_max_ns(0),
            _token: token,
            _subscribers: subscribers,
            _queryables: queryables,
        })
    }

    /// Feeds the node until it has finished or `stop` (a signal) is set, then the
    /// summary. Real-time deadlines are slept to at most `spin_max_us` before, then spun.
    pub fn run(mut self, stop: &AtomicBool, spin_max_us: u64) -> Result<RunSummary> {
        self.spin = SpinMargin::with_max_ns(spin_max_us.saturating_mul(1_000));
        while !stop.load(Ordering::Relaxed) {
            self.node
                .set_queue_overflow(self.queue_overflow.load(Ordering::Relaxed));
            self.take_tokens()?;
            if self.node.is_waiting() {
                self.report_subscribers()?;
            }
            if self.node.finished() {
                break;
            }
            let now = self.clock.now_ns();
            match self.node.next_wake_ns() {
                Some(wake) if wake <= now => {
                    // Everything that arrived by now goes in before the wake-up.
                    while let Some(incoming) = self.try_receive()? {
                        self.deliver(incoming)?;
                    }
                    self.node.handle(now, Input::Wake, &mut self.out);
                    self.after_node()?;
                }
                wake => self.wait(now, wake)?,
            }
        }
        self.finish()
    }

    /// Waits for one message, at most until `wake`: in real time, sleeping until the
    /// spin margin before a deadline and spinning the rest.
    fn wait(&mut self, now: u64, wake: Option<u64>) -> Result<()> {
        let remaining = Duration::from_nanos(wake.map_or(u64::MAX, |w| w - now));
        let paced = self.node.is_running() && self.node.mode() == Pacing::RealTime;
        if !paced {
            return match self.messages.recv_timeout(remaining.min(WAIT_SLICE)) {
                Ok(incoming) => self.deliver(incoming),
                Err(RecvTimeoutError::Timeout) => Ok(()),
                Err(RecvTimeoutError::Disconnected) => bail!("the command subscriber closed"),
            };
        }
        let margin = Duration::from_nanos(self.spin.margin_ns());
        if remaining > margin {
            let sleep = remaining - margin;
            let wake_at = Instant::now() + sleep;
            match self.messages.recv_timeout(sleep) {
                Ok(incoming) => self.deliver(incoming)?,
                Err(RecvTimeoutError::Timeout) => {
                    let overshoot = Instant::now().saturating_duration_since(wake_at);
                    self.spin.record_overshoot_ns(
                        u64::try_from(overshoot.as_nanos()).unwrap_or(u64::MAX),
                    );
                }
                Err(RecvTimeoutError::Disconnected) => bail!("the command subscriber closed"),
            }
            return Ok(());
        }
        let deadline = now.saturating_add(u64::try_from(remaining.as_nanos()).unwrap_or(u64::MAX));
        while self.clock.now_ns() < deadline {
            match self.try_receive()? {
                Some(incoming) => self.deliver(incoming)?,
                None => std::hint::spin_loop(),
            }
        }
        Ok(())
    }

    fn try_receive(&self) -> Result<Option<Incoming>> {
        match self.messages.try_recv() {
            Ok(incoming) => Ok(Some(incoming)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => bail!("the command subscriber closed"),
        }
    }

    fn deliver(&mut self, incoming: Incoming) -> Result<()> {
        let payload = incoming.sample.payload().to_bytes();
        let input = Input::Message {
            subscription: incoming.subscription,
            key: incoming.sample.key_expr().as_str(),
            payload: &payload,
        };
        self.node.handle(incoming.received_ns, input, &mut self.out);
        self.after_node()
    }

    fn take_tokens(&mut self) -> Result<()> {
        while let Ok((key, alive)) = self.tokens.try_recv() {
            let now = self.clock.now_ns();
            self.node
                .handle(now, Input::Token { key: &key, alive }, &mut self.out);
            self.after_node()?;
        }
        Ok(())
    }

    /// Before tick 0: whether something subscribes to each joint's sensor key (an agent
    /// may declare its token before its subscriber; a tick-0 sample sent in between would
    /// be lost, and lockstep would start with a miss).
    fn report_subscribers(&mut self) -> Result<()> {
        for i in 0..self.node.publications().sensor.len() {
            let id = self.node.publications().sensor[i];
            let publisher = &self.out.publishers[id.0];
            let matching = publisher
                .matching_status()
                .wait()
                .map_err(|e| anyhow!("matching status of {}: {e}", publisher.key_expr()))?
                .matching();
            let now = self.clock.now_ns();
            self.node
                .set_sensor_subscribed(now, i, matching, &mut self.out);
            self.after_node()?;
        }
        Ok(())
    }

    /// What the node left for the driver: a failure, the console lines, the step's
    /// trace rows, a fresh info answer.
    fn after_node(&mut self) -> Result<()> {
        if let Some(error) = self.node.take_error() {
            return Err(anyhow::Error::new(error));
        }
        if let Some(error) = self.out.error.take() {
            return Err(error);
        }
        for notice in self.node.drain_notices() {
            let level = if notice.is_warning() { "warning: " } else { "" };
            eprintln!("sim-plant: {level}{notice}");
        }
        if let Some(trace) = &mut self.trace
            && let Some(rows) = self.node.take_trace_rows()
        {
            for row in rows {
                trace.write_row(&row).context("writing the trace")?;
            }
        }
        if self.node.info_generation() != self.info_generation {
            self.info_generation = self.node.info_generation();
            if let Ok(mut shared) = self.info.lock() {
                shared.clear();
                shared.push_str(self.node.info_json());
            }
        }
        Ok(())
    }

    /// The final status and the summary; flushes the trace.
    fn finish(mut self) -> Result<RunSummary> {
        self.node.finish(self.clock.now_ns(), &mut self.out);
        self.after_node()?;
        let trace_rows = match self.trace.take() {
            Some(trace) => {
                let rows = trace.rows();
                trace.finish().context("flushing the trace")?;
                Some(rows)
            }
            None => None,
        };
        let summary = self.node.summary(self.clock.now_ns(), trace_rows);
        eprintln!(
            "sim-plant: stopped ({:?}) after {} ticks, {:.3} s wall",
            summary.stop, summary.ticks, summary.wall_s
        );
        Ok(summary)
    }
}

/// A subscriber's callback: timestamp on zenoh's receive thread, hand over without
/// blocking it. `<prefix>/*/command` also matches the supervisor's e-stop and reset
/// (`skip`), which the node ignores: they are not queued, so they take no command's place.
fn message_callback(
    subscription: SubscriptionId,
    skip: String,
    clock: Clock,
    tx: SyncSender<Incoming>,
    overflow: Arc<AtomicU64>,
) -> impl Fn(Sample) + Send + Sync + 'static {
    move |sample: Sample| {
        let received_ns = clock.now_ns();
        if sample.key_expr().as_str() == skip {
            return;
        }
        let incoming = Incoming {
            subscription,
            received_ns,
            sample,
        };
        if tx.try_send(incoming).is_err() {
            overflow.fetch_add(1, Ordering::Relaxed);
        }
    }
}
