//! The Zenoh driver: runs any node (`protocol::node::Node`) in a process. It declares
//! the node's publishers with the QoS of their traffic, its subscribers, the liveliness
//! tokens it watches and holds, its queryables and the publications whose subscribers it
//! wants to hear about; it feeds the node what arrives and wakes it at the time it asks
//! for, on the process's monotonic clock. Every message is stamped when zenoh hands it
//! over, and the node gets that time.
//!
//! Two ways to deliver, chosen per run ([`Delivery`]):
//! - [`Delivery::InCallback`]: the node handles each message inside zenoh's receive
//!   callback, under the node's mutex, and its answer goes out from there. This saves
//!   the wake-up of a second thread per message (the agents' real-time default). Not
//!   for lockstep: a put that waits on a full queue would stall the receive thread that
//!   drains it.
//! - [`Delivery::Queued`]: callbacks only copy the message into a bounded queue; the
//!   driver's thread takes it from there. A full queue drops the message and counts it.
//!   Tokens, queries and subscriber changes queue apart, so a backlog of messages never
//!   drops one.
//!
//! Either way the driver's thread handles the wake-ups, sleeping until the next one;
//! in real time it may spin the last part of that wait ([`Spin`]), taking messages as
//! they come. A query on a queryable with a standing answer
//! ([`protocol::node::Outbox::set_answer`]) is answered on zenoh's thread from that
//! answer, without the node; one whose work does not belong in the node's loop (designing
//! a regulator, writing a file) can be handed to the process ([`RunOptions::delegate`]).
//!
//! With [`RunOptions::stamp_transit`] every put carries a zenoh timestamp (the system
//! clock, through the session's HLC) and every stamped message that arrives is timed
//! against this machine's system clock: the transit time per subscription, publisher's
//! put to this process's callback ([`RunReport::transit_us`]). Across machines the
//! figures are as good as the clocks' synchronisation; a message stamped in this
//! process's future is counted, not timed.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{
    Receiver, RecvTimeoutError, Sender, SyncSender, TryRecvError, TrySendError, channel,
    sync_channel,
};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::latency::{LatencyHistogram, LatencySummary};
use protocol::node::{
    Declarations, Input, Node, Outbox, PayloadEncoding, PublicationId, QueryId, QueryableId,
    SubscriptionId,
};
use thiserror::Error;
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::matching::MatchingListener;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};

use crate::context::{ZenohContext, ZenohError};
use crate::qos::{declare_publisher, json_encoding, wire_encoding};
use crate::spin::SpinMargin;

/// How messages reach the node (module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    InCallback,
    Queued { depth: usize },
}

/// How the driver waits for a real-time wake-up (no spin in lockstep).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Spin {
    /// Sleep the whole wait.
    Never,
    /// Spin the last part of each wait.
    Fixed(Duration),
    /// Spin a margin that follows the sleep overshoot seen, up to `max` ([`SpinMargin`]).
    Adaptive { max: Duration },
}

/// How a node is run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Decides the congestion control of control and truth traffic.
    pub pacing: Pacing,
    pub delivery: Delivery,
    pub spin: Spin,
    /// Checked at least every `poll` (Ctrl-C); the run ends when it is set.
    pub stop: Arc<AtomicBool>,
    pub poll: Duration,
    /// The run ends this long after it started, whatever the node says.
    pub duration: Option<Duration>,
    /// Once the node has finished by itself, keep its token until the token on this key
    /// goes, at most this long. In lockstep a process's last message and its token's
    /// removal travel on different lanes, which zenoh does not order: a plant that saw
    /// the token go first would count the last message as missed.
    pub linger: Option<(String, Duration)>,
    /// Measure the answer time: from a message on this subscription reaching the driver
    /// to the return of the first put on this publication that handling it made.
    pub answer_time: Option<(SubscriptionId, PublicationId)>,
    /// Queryables whose queries go to the process instead of the node (work off the
    /// node's loop, answered by the process's own thread).
    pub delegate: Vec<(QueryableId, QueryHandler)>,
    /// The longest the token waits for the subscribers of
    /// [`Declarations::announce_after`]; then it is declared anyway (and counted), so a
    /// missing peer shows as that peer missing rather than as this process hanging.
    pub announce_within: Duration,
    /// Stamp every put and time every stamped arrival (module documentation).
    pub stamp_transit: bool,
}

/// Takes a delegated query ([`RunOptions::delegate`]) on zenoh's thread: it must hand
/// it on without blocking.
#[derive(Clone)]
pub struct QueryHandler(pub Arc<dyn Fn(Query) + Send + Sync>);

impl std::fmt::Debug for QueryHandler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("QueryHandler")
    }
}

impl RunOptions {
    pub fn new(pacing: Pacing, stop: Arc<AtomicBool>) -> Self {
        Self {
            pacing,
            delivery: match pacing {
                Pacing::RealTime => Delivery::InCallback,
                Pacing::Lockstep => Delivery::Queued { depth: 256 },
            },
            spin: Spin::Never,
            stop,
            poll: Duration::from_millis(50),
            duration: None,
            linger: None,
            answer_time: None,
            delegate: Vec::new(),
            announce_within: ANNOUNCE_WITHIN,
            stamp_transit: false,
        }
    }
}

/// [`RunOptions::announce_within`] by default.
pub const ANNOUNCE_WITHIN: Duration = Duration::from_secs(30);

/// How often the token's wait looks at the subscribers.
const ANNOUNCE_POLL: Duration = Duration::from_millis(10);

/// What a process's hook may return to end the run (a trace it cannot write, a node
/// that failed).
pub type HookError = Box<dyn std::error::Error + Send + Sync>;

/// Why a node could not be run, or its run ended in error.
#[derive(Debug, Error)]
pub enum RunError {
    #[error(transparent)]
    Declare(#[from] ZenohError),
    #[error("a zenoh callback still held the node 5 s after its subscribers were undeclared")]
    StillInUse,
    #[error(
        "delivery in the receive callback is for real time only: in lockstep a waiting put would stall the receive thread"
    )]
    InCallbackInLockstep,
    #[error("the queue from zenoh's callbacks closed")]
    QueueClosed,
    #[error("{0}")]
    Hook(HookError),
}

/// What the driver counted over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RunCounters {
    pub messages: u64,
    pub wakes: u64,
    pub token_events: u64,
    pub matching_events: u64,
    /// Queries handed to the node.
    pub queries: u64,
    /// Queries answered from a standing answer, without the node.
    pub standing_answers: u64,
    /// How long the token waited for the subscribers of
    /// [`Declarations::announce_after`], ms.
    pub announce_wait_ms: u64,
    /// 1 if [`RunOptions::announce_within`] passed first and the token was declared
    /// without them.
    pub announced_unmatched: u64,
    /// Puts or replies zenoh refused.
    pub send_failures: u64,
    /// Messages dropped because the queue to the driver's thread was full.
    pub queue_full: u64,
}

impl RunReport {
    /// A console line about the wait for [`Declarations::announce_after`], when it is
    /// worth one: the token went out without those subscribers, or after a second or more.
    pub fn announce_notice(&self) -> Option<String> {
        let waited_ms = self.counters.announce_wait_ms;
        if self.counters.announced_unmatched > 0 {
            Some(format!(
                "announced itself after {waited_ms} ms without the subscribers it waits for \
                 (are its peers running, on the same mesh?): their first messages may be lost"
            ))
        } else if waited_ms >= 1000 {
            Some(format!(
                "announced itself after {waited_ms} ms, once its peers could hear it"
            ))
        } else {
            None
        }
    }
}

/// What the driver knows of a run: its counters, zenoh's refusals per publication, the
/// answer times, and (at the end) when it ended.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    pub counters: RunCounters,
    /// Puts zenoh refused, by [`PublicationId`].
    pub failed_puts: Vec<u64>,
    /// Puts zenoh took, by [`PublicationId`].
    pub puts: Vec<u64>,
    /// With [`RunOptions::answer_time`].
    pub answer: Option<LatencyHistogram>,
    /// The time of the input last handed to the node (for a hook that hands the node
    /// something at that time).
    pub last_input_ns: u64,
    /// The driver's clock (the node's time base) when the run ended: the node's
    /// [`Node::stop`].
    pub ended_ns: u64,
    /// With [`RunOptions::stamp_transit`]: per subscription, its key expression and the
    /// transit times of the stamped messages on it.
    pub transit: Vec<Transit>,
}

/// Transit times of the stamped messages on one subscription ([`RunOptions::stamp_transit`]).
#[derive(Debug, Clone)]
pub struct Transit {
    pub key_expr: String,
    pub histogram: LatencyHistogram,
    /// Stamped later than this process's clock read on arrival (clocks apart).
    pub stamped_ahead: u64,
}

impl RunReport {
    /// The transit times by subscription key expression, for a summary; empty without
    /// [`RunOptions::stamp_transit`] and for subscriptions nothing stamped arrived on.
    pub fn transit_us(&self) -> std::collections::BTreeMap<String, LatencySummary> {
        self.transit
            .iter()
            .filter(|t| t.histogram.count() > 0)
            .map(|t| (t.key_expr.clone(), t.histogram.summary()))
            .collect()
    }
}

type Hook<N> = Box<dyn FnMut(&mut N, &RunReport) -> Result<(), HookError> + Send>;

/// The node with the means to send what it returns.
struct Shared<N> {
    node: N,
    outbox: ZenohOutbox,
    report: RunReport,
    /// Called after every input, under the node's lock (the process's logging, files).
    after_input: Hook<N>,
    /// The run has ended: nothing more is handed to the node.
    stopped: bool,
    /// What a hook returned to end the run.
    failure: Option<HookError>,
}

struct ZenohOutbox {
    publishers: Vec<Publisher<'static>>,
    failed_puts: Vec<u64>,
    puts: Vec<u64>,
    /// Queries waiting for their reply: (id, query, the queryable's key). The reply goes
    /// on the queryable's own key: a query may ask with a wildcard (`<p>/**/info`), and
    /// a reply must name one key.
    pending: Vec<(QueryId, Query, String)>,
    reply_failures: u64,
    /// Standing answers by queryable, read by the queryables' callbacks.
    answers: Vec<Arc<Mutex<Option<Vec<u8>>>>>,
    /// The publication whose first put is timed ([`RunOptions::answer_time`]), and when
    /// that put returned in the input being handled.
    timed: Option<PublicationId>,
    timed_put_at: Option<Instant>,
    /// With [`RunOptions::stamp_transit`]: the session whose HLC stamps the puts.
    stamper: Option<zenoh::Session>,
}

impl ZenohOutbox {
    fn send_failures(&self) -> u64 {
        self.failed_puts.iter().sum::<u64>() + self.reply_failures
    }
}

impl Outbox for ZenohOutbox {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        let sent = self
            .publishers
            .get(publication.0)
            .is_some_and(|p| match &self.stamper {
                Some(session) => p
                    .put(payload)
                    .timestamp(session.new_timestamp())
                    .wait()
                    .is_ok(),
                None => p.put(payload).wait().is_ok(),
            });
        let counts = if sent {
            &mut self.puts
        } else {
            &mut self.failed_puts
        };
        if let Some(count) = counts.get_mut(publication.0) {
            *count += 1;
        }
        if self.timed == Some(publication) && self.timed_put_at.is_none() {
            self.timed_put_at = Some(Instant::now());
        }
    }

    fn reply(&mut self, query: QueryId, payload: &[u8]) {
        let Some(at) = self.pending.iter().position(|(id, _, _)| *id == query) else {
            self.reply_failures += 1;
            return;
        };
        let (_, query, key) = self.pending.swap_remove(at);
        if query
            .reply(key, payload)
            .encoding(json_encoding())
            .wait()
            .is_err()
        {
            self.reply_failures += 1;
        }
    }

    fn set_answer(&mut self, queryable: QueryableId, payload: &[u8]) {
        if let Some(slot) = self.answers.get(queryable.0) {
            let mut slot = slot.lock().unwrap_or_else(PoisonError::into_inner);
            let answer = slot.get_or_insert_with(Vec::new);
            answer.clear();
            answer.extend_from_slice(payload);
        }
    }
}

/// Something that arrived, owned, for the queue to the driver's thread.
enum Arrival {
    Message {
        subscription: SubscriptionId,
        sample: Sample,
        received: Instant,
        /// Put to arrival, for a stamped sample (`Err`: stamped ahead of this clock).
        transit: Option<Result<Duration, ()>>,
    },
    Token(Sample),
    Matching(PublicationId, bool),
    Query(QueryableId, Query, Arc<str>),
}

fn lock<N>(shared: &Mutex<Shared<N>>) -> MutexGuard<'_, Shared<N>> {
    // A panic while handling is a bug; the node's state is still the best there is.
    shared.lock().unwrap_or_else(PoisonError::into_inner)
}

fn since_ns(start: Instant, at: Instant) -> u64 {
    u64::try_from(at.saturating_duration_since(start).as_nanos()).unwrap_or(u64::MAX)
}

fn elapsed_ns(start: Instant) -> u64 {
    since_ns(start, Instant::now())
}

/// Runs the hook after an input; a hook's error ends the run.
fn after<N>(shared: &mut Shared<N>, query_answers: &AtomicU64, queue_full: &AtomicU64) {
    let Shared {
        node,
        outbox,
        report,
        after_input,
        stopped,
        failure,
    } = shared;
    report.counters.send_failures = outbox.send_failures();
    report.counters.queue_full = queue_full.load(Ordering::Relaxed);
    report.counters.standing_answers = query_answers.load(Ordering::Relaxed);
    report.failed_puts.copy_from_slice(&outbox.failed_puts);
    report.puts.copy_from_slice(&outbox.puts);
    if let Err(e) = after_input(node, report)
        && failure.is_none()
    {
        *failure = Some(e);
        *stopped = true;
    }
}

/// What the callbacks and the driver's thread share besides the node.
struct Context {
    start: Instant,
    query_ids: AtomicU64,
    standing_answers: AtomicU64,
    queue_full: AtomicU64,
    answer_time: Option<(SubscriptionId, PublicationId)>,
}

/// Feeds one arrival to the node.
fn deliver<N: Node>(shared: &Mutex<Shared<N>>, cx: &Context, arrival: Arrival) {
    let mut guard = lock(shared);
    let state = &mut *guard;
    if state.stopped || state.node.finished() {
        return;
    }
    let Shared {
        node,
        outbox,
        report,
        ..
    } = state;
    match arrival {
        Arrival::Message {
            subscription,
            sample,
            received,
            transit,
        } => {
            report.counters.messages += 1;
            if let (Some(transit), Some(slot)) = (transit, report.transit.get_mut(subscription.0)) {
                match transit {
                    Ok(d) => slot
                        .histogram
                        .record_ns(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
                    Err(()) => slot.stamped_ahead += 1,
                }
            }
            report.last_input_ns = since_ns(cx.start, received);
            let payload = sample.payload().to_bytes();
            let timed = cx
                .answer_time
                .filter(|(timed_subscription, _)| *timed_subscription == subscription);
            outbox.timed = timed.map(|(_, publication)| publication);
            outbox.timed_put_at = None;
            node.handle(
                report.last_input_ns,
                Input::Message {
                    subscription,
                    key: sample.key_expr().as_str(),
                    payload: &payload,
                },
                outbox,
            );
            if let (Some(put_at), Some(histogram)) = (outbox.timed_put_at, &mut report.answer) {
                histogram.record_ns(since_ns(received, put_at));
            }
            outbox.timed = None;
        }
        Arrival::Token(sample) => {
            report.counters.token_events += 1;
            report.last_input_ns = elapsed_ns(cx.start);
            node.handle(
                report.last_input_ns,
                Input::Token {
                    key: sample.key_expr().as_str(),
                    alive: sample.kind() == SampleKind::Put,
                },
                outbox,
            );
        }
        Arrival::Matching(publication, matching) => {
            report.counters.matching_events += 1;
            report.last_input_ns = elapsed_ns(cx.start);
            node.handle(
                report.last_input_ns,
                Input::Matching {
                    publication,
                    matching,
                },
                outbox,
            );
        }
        Arrival::Query(queryable, query, key) => {
            report.counters.queries += 1;
            let id = QueryId(cx.query_ids.fetch_add(1, Ordering::Relaxed));
            let payload = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            outbox.pending.push((id, query, key.to_string()));
            report.last_input_ns = elapsed_ns(cx.start);
            node.handle(
                report.last_input_ns,
                Input::Query {
                    queryable,
                    id,
                    payload: &payload,
                },
                outbox,
            );
            // A node that does not answer at once gets no second chance: drop the query
            // (zenoh then tells the asker there is no reply) rather than keep it forever.
            outbox.pending.retain(|(pending, _, _)| *pending != id);
        }
    }
    after(state, &cx.standing_answers, &cx.queue_full);
}

/// Wakes the node (its time has come), after whatever already arrived.
fn wake<N: Node>(shared: &Mutex<Shared<N>>, cx: &Context) {
    let mut guard = lock(shared);
    let state = &mut *guard;
    if state.stopped || state.node.finished() {
        return;
    }
    state.report.counters.wakes += 1;
    state.report.last_input_ns = elapsed_ns(cx.start);
    state
        .node
        .handle(state.report.last_input_ns, Input::Wake, &mut state.outbox);
    after(state, &cx.standing_answers, &cx.queue_full);
}

/// The zenoh declarations that must live as long as the run.
struct Declared {
    _subscribers: Vec<Subscriber<()>>,
    _token_watchers: Vec<Subscriber<()>>,
    _queryables: Vec<Queryable<()>>,
    _matching: Vec<MatchingListener<()>>,
    _token: Option<LivelinessToken>,
}

/// Where the callbacks put what they do not deliver at once.
#[derive(Clone)]
struct Queues {
    /// Messages, bounded; `None` only nudges the driver's thread to look at `side`.
    messages: Option<SyncSender<Option<Arrival>>>,
    /// Tokens, queries and subscriber changes: rare, never dropped.
    side: Sender<Arrival>,
}

/// Runs `node` on `session` until it finishes, `options.stop` is set or its duration
/// has passed; returns the node (for its summary) and the driver's report.
pub fn run_node<N: Node + Send + 'static>(
    session: &zenoh::Session,
    node: N,
    options: &RunOptions,
) -> Result<(N, RunReport), RunError> {
    run_node_with(session, node, options, |_, _| Ok(()))
}

/// [`run_node`], calling `after_input` after every input under the node's lock (for the
/// process to log what the node noted, write its files, hand it finished off-loop work);
/// an error it returns ends the run with that error.
pub fn run_node_with<N: Node + Send + 'static>(
    session: &zenoh::Session,
    node: N,
    options: &RunOptions,
    after_input: impl FnMut(&mut N, &RunReport) -> Result<(), HookError> + Send + 'static,
) -> Result<(N, RunReport), RunError> {
    if options.delivery == Delivery::InCallback && options.pacing == Pacing::Lockstep {
        return Err(RunError::InCallbackInLockstep);
    }
    let declarations = node.declarations();
    let mut publishers = Vec::with_capacity(declarations.publications.len());
    for publication in &declarations.publications {
        let encoding = match publication.encoding {
            PayloadEncoding::Wire => wire_encoding(),
            PayloadEncoding::Json => json_encoding(),
        };
        publishers.push(
            declare_publisher(
                session,
                publication.key.clone(),
                publication.traffic,
                options.pacing,
                encoding,
            )
            .context_zenoh(format!("declaring the publisher on {}", publication.key))?,
        );
    }
    let (side_tx, side_rx) = channel::<Arrival>();
    let (message_tx, message_rx) = match options.delivery {
        Delivery::InCallback => (None, None),
        Delivery::Queued { depth } => {
            let (tx, rx) = sync_channel(depth.max(1));
            (Some(tx), Some(rx))
        }
    };
    let queues = Queues {
        messages: message_tx,
        side: side_tx,
    };
    // Subscriber changes always go through the side queue: zenoh may report one while
    // its listener is being declared, under this thread's lock of the publishers.
    let mut matching = Vec::with_capacity(declarations.watch_matching.len());
    for &publication in &declarations.watch_matching {
        let Some(publisher) = publishers.get(publication.0) else {
            continue;
        };
        let side = queues.side.clone();
        let key = publisher.key_expr().to_string();
        matching.push(
            publisher
                .matching_listener()
                .callback(move |status| {
                    let _ = side.send(Arrival::Matching(publication, status.matching()));
                })
                .wait()
                .context_zenoh(format!("declaring the matching listener on {key}"))?,
        );
        let now = publisher
            .matching_status()
            .wait()
            .context_zenoh(format!("asking the matching status of {key}"))?;
        let _ = queues
            .side
            .send(Arrival::Matching(publication, now.matching()));
    }
    let answers: Vec<Arc<Mutex<Option<Vec<u8>>>>> = declarations
        .queryables
        .iter()
        .map(|_| Arc::new(Mutex::new(None)))
        .collect();
    let shared = Arc::new(Mutex::new(Shared {
        node,
        outbox: ZenohOutbox {
            failed_puts: vec![0; publishers.len()],
            puts: vec![0; publishers.len()],
            publishers,
            pending: Vec::new(),
            reply_failures: 0,
            answers: answers.clone(),
            timed: None,
            timed_put_at: None,
            stamper: options.stamp_transit.then(|| session.clone()),
        },
        report: RunReport {
            counters: RunCounters::default(),
            failed_puts: vec![0; declarations.publications.len()],
            puts: vec![0; declarations.publications.len()],
            answer: options.answer_time.map(|_| LatencyHistogram::new()),
            last_input_ns: 0,
            ended_ns: 0,
            transit: if options.stamp_transit {
                declarations
                    .subscriptions
                    .iter()
                    .map(|key_expr| Transit {
                        key_expr: key_expr.clone(),
                        histogram: LatencyHistogram::new(),
                        stamped_ahead: 0,
                    })
                    .collect()
            } else {
                Vec::new()
            },
        },
        after_input: Box::new(after_input),
        stopped: false,
        failure: None,
    }));
    let cx = Arc::new(Context {
        start: Instant::now(),
        query_ids: AtomicU64::new(0),
        standing_answers: AtomicU64::new(0),
        queue_full: AtomicU64::new(0),
        answer_time: options.answer_time,
    });
    let hand_over = {
        let shared = Arc::clone(&shared);
        let cx = Arc::clone(&cx);
        let queues = queues.clone();
        move |arrival: Arrival| {
            let Some(messages) = &queues.messages else {
                return deliver(&shared, &cx, arrival);
            };
            let arrival = match arrival {
                Arrival::Message { .. } => arrival,
                other => {
                    let _ = queues.side.send(other);
                    // If the queue is full the driver's thread is busy with it and sees
                    // the side queue on its next turn anyway.
                    let _ = messages.try_send(None);
                    return;
                }
            };
            match messages.try_send(Some(arrival)) {
                Ok(()) | Err(TrySendError::Disconnected(_)) => {}
                Err(TrySendError::Full(_)) => {
                    cx.queue_full.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    };
    let hand_over = Arc::new(hand_over);
    let mut declared = declare_all(
        session,
        &declarations,
        &hand_over,
        &answers,
        &cx,
        matching,
        &options.delegate,
    )?;
    if let Some(key) = &declarations.token {
        let (waited, matched) = await_subscribers(&shared, &declarations.announce_after, options);
        {
            let mut guard = lock(&shared);
            let counters = &mut guard.report.counters;
            counters.announce_wait_ms = u64::try_from(waited.as_millis()).unwrap_or(u64::MAX);
            counters.announced_unmatched = u64::from(!matched);
        }
        declared._token = Some(
            session
                .liveliness()
                .declare_token(key.clone())
                .wait()
                .context_zenoh(format!("declaring the liveliness token {key}"))?,
        );
    }

    let ended = drive(&shared, &cx, options, message_rx.as_ref(), &side_rx);
    let finished_by_itself = lock(&shared).node.finished();
    // Nothing is handled from here on: the callbacks see the node finished, or stopped.
    {
        let mut guard = lock(&shared);
        let state = &mut *guard;
        state.stopped = true;
        let now = elapsed_ns(cx.start);
        state.report.ended_ns = now;
        state.report.last_input_ns = now;
        state.node.stop(now, &mut state.outbox);
        after(state, &cx.standing_answers, &cx.queue_full);
    }
    if ended.is_ok()
        && finished_by_itself
        && let Some((key, within)) = &options.linger
    {
        let watch = session
            .liveliness()
            .declare_subscriber(key.as_str())
            .history(true)
            .with(zenoh::handlers::FifoChannel::new(64))
            .wait()
            .context_zenoh(format!("declaring the liveliness subscriber on {key}"))?;
        crate::session::token_gone_within(&watch, key, *within, &options.stop);
    }
    drop(declared);
    drop(hand_over);
    // zenoh may still be inside a callback that holds a clone: wait for it to return.
    let mut shared = shared;
    let deadline = Instant::now() + Duration::from_secs(5);
    let shared = loop {
        match Arc::try_unwrap(shared) {
            Ok(mutex) => break mutex.into_inner().unwrap_or_else(PoisonError::into_inner),
            Err(_) if Instant::now() >= deadline => return Err(RunError::StillInUse),
            Err(again) => {
                shared = again;
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    };
    ended?;
    if let Some(failure) = shared.failure {
        return Err(RunError::Hook(failure));
    }
    let mut report = shared.report;
    report.counters.queue_full = cx.queue_full.load(Ordering::Relaxed);
    report.counters.standing_answers = cx.standing_answers.load(Ordering::Relaxed);
    Ok((shared.node, report))
}

/// The driver's thread: wake-ups, the side queue, and the message queue in Queued
/// delivery. Returns when the run ends.
fn drive<N: Node>(
    shared: &Mutex<Shared<N>>,
    cx: &Context,
    options: &RunOptions,
    messages: Option<&Receiver<Option<Arrival>>>,
    side: &Receiver<Arrival>,
) -> Result<(), RunError> {
    let ends_at = options.duration.map(|d| cx.start + d);
    let poll_ns = u64::try_from(options.poll.as_nanos()).unwrap_or(u64::MAX);
    let mut margin = match options.spin {
        Spin::Never => None,
        Spin::Fixed(d) => {
            let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
            Some(SpinMargin::new(ns, ns, 0, 1.0))
        }
        Spin::Adaptive { max } => Some(SpinMargin::with_max_ns(
            u64::try_from(max.as_nanos()).unwrap_or(u64::MAX),
        )),
    }
    .filter(|_| options.pacing == Pacing::RealTime);
    // Takes every queued message without waiting.
    let take_queued = || -> Result<(), RunError> {
        let Some(rx) = messages else { return Ok(()) };
        loop {
            match rx.try_recv() {
                Ok(Some(arrival)) => deliver(shared, cx, arrival),
                Ok(None) => {}
                Err(TryRecvError::Empty) => return Ok(()),
                Err(TryRecvError::Disconnected) => return Err(RunError::QueueClosed),
            }
        }
    };
    loop {
        if options.stop.load(Ordering::Relaxed) || ends_at.is_some_and(|at| Instant::now() >= at) {
            return Ok(());
        }
        while let Ok(arrival) = side.try_recv() {
            deliver(shared, cx, arrival);
        }
        let next_wake = {
            let guard = lock(shared);
            if guard.stopped || guard.node.finished() {
                return Ok(());
            }
            guard.node.next_wake_ns()
        };
        let now = elapsed_ns(cx.start);
        let polled = now.saturating_add(poll_ns);
        let until = next_wake.unwrap_or(u64::MAX).min(polled);
        if until > now {
            // Spin only before a wake-up of the node's, not before a poll.
            let spin_ns = match (&margin, next_wake) {
                (Some(m), Some(at)) if at <= polled => m.margin_ns(),
                _ => 0,
            };
            let sleep_until = until.saturating_sub(spin_ns);
            if sleep_until > now {
                let wait = Duration::from_nanos(sleep_until - now);
                let slept = match messages {
                    Some(rx) => match rx.recv_timeout(wait) {
                        Ok(Some(arrival)) => {
                            deliver(shared, cx, arrival);
                            continue;
                        }
                        Ok(None) => continue,
                        Err(RecvTimeoutError::Timeout) => true,
                        Err(RecvTimeoutError::Disconnected) => return Err(RunError::QueueClosed),
                    },
                    None => {
                        std::thread::sleep(wait);
                        true
                    }
                };
                if slept
                    && spin_ns > 0
                    && let Some(m) = &mut margin
                {
                    m.record_overshoot_ns(elapsed_ns(cx.start).saturating_sub(sleep_until));
                }
            }
            while elapsed_ns(cx.start) < until {
                take_queued()?;
                std::hint::spin_loop();
            }
        }
        if next_wake.is_some_and(|at| elapsed_ns(cx.start) >= at) {
            // Everything that arrived by now goes in before the wake-up.
            while let Ok(arrival) = side.try_recv() {
                deliver(shared, cx, arrival);
            }
            take_queued()?;
            wake(shared, cx);
        }
    }
}

fn declare_all<F>(
    session: &zenoh::Session,
    declarations: &Declarations,
    hand_over: &Arc<F>,
    answers: &[Arc<Mutex<Option<Vec<u8>>>>],
    cx: &Arc<Context>,
    matching: Vec<MatchingListener<()>>,
    delegate: &[(QueryableId, QueryHandler)],
) -> Result<Declared, RunError>
where
    F: Fn(Arrival) + Send + Sync + 'static,
{
    let mut subscribers = Vec::with_capacity(declarations.subscriptions.len());
    for (index, expr) in declarations.subscriptions.iter().enumerate() {
        let hand_over = Arc::clone(hand_over);
        subscribers.push(
            session
                .declare_subscriber(expr.clone())
                .callback(move |sample| {
                    let received = Instant::now();
                    let transit = sample.timestamp().map(|stamp| {
                        std::time::SystemTime::now()
                            .duration_since(stamp.get_time().to_system_time())
                            .map_err(|_| ())
                    });
                    hand_over(Arrival::Message {
                        subscription: SubscriptionId(index),
                        sample,
                        received,
                        transit,
                    })
                })
                .wait()
                .context_zenoh(format!("declaring the subscriber on {expr}"))?,
        );
    }
    let mut token_watchers = Vec::with_capacity(declarations.watched_tokens.len());
    for expr in &declarations.watched_tokens {
        let hand_over = Arc::clone(hand_over);
        token_watchers.push(
            session
                .liveliness()
                .declare_subscriber(expr.clone())
                .history(true)
                .callback(move |sample| hand_over(Arrival::Token(sample)))
                .wait()
                .context_zenoh(format!("declaring the liveliness subscriber on {expr}"))?,
        );
    }
    let mut queryables = Vec::with_capacity(declarations.queryables.len());
    for (index, key) in declarations.queryables.iter().enumerate() {
        let hand_over = Arc::clone(hand_over);
        let own_key: Arc<str> = Arc::from(key.as_str());
        let answer = answers.get(index).cloned();
        let cx = Arc::clone(cx);
        if let Some((_, handler)) = delegate.iter().find(|(id, _)| id.0 == index) {
            let handler = Arc::clone(&handler.0);
            queryables.push(
                session
                    .declare_queryable(key.clone())
                    .callback(move |query| handler(query))
                    .wait()
                    .context_zenoh(format!("declaring the queryable on {key}"))?,
            );
            continue;
        }
        queryables.push(
            session
                .declare_queryable(key.clone())
                .callback(move |query| {
                    let standing = answer.as_ref().and_then(|slot| {
                        slot.lock().unwrap_or_else(PoisonError::into_inner).clone()
                    });
                    match standing {
                        Some(payload) => {
                            cx.standing_answers.fetch_add(1, Ordering::Relaxed);
                            // A failed reply only affects the tool that asked.
                            let _ = query
                                .reply(own_key.as_ref(), payload)
                                .encoding(json_encoding())
                                .wait();
                        }
                        None => hand_over(Arrival::Query(
                            QueryableId(index),
                            query,
                            Arc::clone(&own_key),
                        )),
                    }
                })
                .wait()
                .context_zenoh(format!("declaring the queryable on {key}"))?,
        );
    }
    // The token comes after all of these ([`run_node_with`]), so whoever waits for it
    // finds every subscriber in place.
    Ok(Declared {
        _subscribers: subscribers,
        _token_watchers: token_watchers,
        _queryables: queryables,
        _matching: matching,
        _token: None,
    })
}

/// Waits until every publication of `announce_after` has a subscriber, at most
/// `options.announce_within` (and not past a stop): how long it waited, and whether all
/// had one.
fn await_subscribers<N: Node>(
    shared: &Mutex<Shared<N>>,
    announce_after: &[PublicationId],
    options: &RunOptions,
) -> (Duration, bool) {
    let started = Instant::now();
    loop {
        let matched = {
            let guard = lock(shared);
            announce_after.iter().all(|id| {
                guard.outbox.publishers.get(id.0).is_none_or(|publisher| {
                    publisher
                        .matching_status()
                        .wait()
                        .is_ok_and(|status| status.matching())
                })
            })
        };
        let waited = started.elapsed();
        if matched || waited >= options.announce_within || options.stop.load(Ordering::Relaxed) {
            return (waited, matched);
        }
        std::thread::sleep(ANNOUNCE_POLL);
    }
}
