//! The Zenoh driver: runs any node (`protocol::node::Node`) in a process. It declares
//! the node's publishers with the QoS of their traffic, its subscribers, the liveliness
//! tokens it watches and holds, and its queryables; it feeds the node what arrives and
//! wakes it at the time it asks for, on the process's monotonic clock.
//!
//! Two ways to deliver, chosen per run ([`Delivery`]):
//! - [`Delivery::InCallback`]: the node handles each message inside zenoh's receive
//!   callback, under the node's mutex, and its answer goes out from there. This saves
//!   the wake-up of a second thread per message (the agents' real-time default). Not
//!   for lockstep: a put that waits on a full queue would stall the receive thread that
//!   drains it.
//! - [`Delivery::Queued`]: callbacks only copy the message into a bounded queue; the
//!   driver's thread takes it from there. A full queue drops the message and counts it.
//!
//! Either way the driver's thread handles the wake-ups, sleeping until the next one
//! (and spinning the last `spin` of it, if asked, for a tighter deadline).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::node::{
    Declarations, Input, Node, Outbox, PayloadEncoding, PublicationId, QueryId, QueryableId,
    SubscriptionId,
};
use thiserror::Error;
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};

use crate::context::{ZenohContext, ZenohError};
use crate::qos::{declare_publisher, json_encoding, publisher_qos, wire_encoding};

/// How messages reach the node (module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    InCallback,
    Queued { depth: usize },
}

/// How a node is run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Decides the congestion control of control and truth traffic.
    pub pacing: Pacing,
    pub delivery: Delivery,
    /// The last part of each wait for a wake-up spent spinning instead of sleeping.
    pub spin: Duration,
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
}

impl RunOptions {
    pub fn new(pacing: Pacing, stop: Arc<AtomicBool>) -> Self {
        Self {
            pacing,
            delivery: match pacing {
                Pacing::RealTime => Delivery::InCallback,
                Pacing::Lockstep => Delivery::Queued { depth: 256 },
            },
            spin: Duration::ZERO,
            stop,
            poll: Duration::from_millis(50),
            duration: None,
            linger: None,
        }
    }
}

/// Why a node could not be run.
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
}

/// What the driver counted over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RunCounters {
    pub messages: u64,
    pub wakes: u64,
    pub token_events: u64,
    pub queries: u64,
    /// Puts or replies zenoh refused.
    pub send_failures: u64,
    /// Messages dropped because the queue to the driver's thread was full.
    pub queue_full: u64,
}

/// The node with the means to send what it returns.
struct Shared<N> {
    node: N,
    outbox: ZenohOutbox,
    counters: RunCounters,
    /// Called after every input, under the node's lock (the process's logging).
    after_input: Box<dyn FnMut(&mut N) + Send>,
    /// The run has ended: nothing more is handed to the node.
    stopped: bool,
}

struct ZenohOutbox {
    publishers: Vec<Publisher<'static>>,
    /// Queries waiting for their reply: (id, query, the queryable's key). The reply goes
    /// on the queryable's own key: a query may ask with a wildcard (`<p>/**/info`), and
    /// a reply must name one key.
    pending: Vec<(QueryId, Query, String)>,
    send_failures: u64,
}

impl Outbox for ZenohOutbox {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        let sent = self
            .publishers
            .get(publication.0)
            .map(|p| p.put(payload).wait());
        if !matches!(sent, Some(Ok(()))) {
            self.send_failures += 1;
        }
    }

    fn reply(&mut self, query: QueryId, payload: &[u8]) {
        let Some(at) = self.pending.iter().position(|(id, _, _)| *id == query) else {
            self.send_failures += 1;
            return;
        };
        let (_, query, key) = self.pending.swap_remove(at);
        if query
            .reply(key, payload)
            .encoding(json_encoding())
            .wait()
            .is_err()
        {
            self.send_failures += 1;
        }
    }
}

/// Something that arrived, owned, for the queue to the driver's thread.
enum Arrival {
    Message(SubscriptionId, Sample),
    Token(Sample),
    Query(QueryableId, Query, Arc<str>),
}

fn lock<N>(shared: &Mutex<Shared<N>>) -> MutexGuard<'_, Shared<N>> {
    // A panic while handling is a bug; the node's state is still the best there is.
    shared.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Feeds one arrival to the node at the driver's time.
fn deliver<N: Node>(
    shared: &Mutex<Shared<N>>,
    start: Instant,
    arrival: Arrival,
    query_ids: &AtomicU64,
) {
    let mut guard = lock(shared);
    let Shared {
        node,
        outbox,
        counters,
        after_input,
        stopped,
    } = &mut *guard;
    if *stopped || node.finished() {
        return;
    }
    let now_ns = elapsed_ns(start);
    match arrival {
        Arrival::Message(subscription, sample) => {
            counters.messages += 1;
            let payload = sample.payload().to_bytes();
            node.handle(
                now_ns,
                Input::Message {
                    subscription,
                    key: sample.key_expr().as_str(),
                    payload: &payload,
                },
                outbox,
            );
        }
        Arrival::Token(sample) => {
            counters.token_events += 1;
            node.handle(
                now_ns,
                Input::Token {
                    key: sample.key_expr().as_str(),
                    alive: sample.kind() == SampleKind::Put,
                },
                outbox,
            );
        }
        Arrival::Query(queryable, query, key) => {
            counters.queries += 1;
            let id = QueryId(query_ids.fetch_add(1, Ordering::Relaxed));
            let payload = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            outbox.pending.push((id, query, key.to_string()));
            node.handle(
                now_ns,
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
    counters.send_failures = outbox.send_failures;
    after_input(node);
}

fn elapsed_ns(start: Instant) -> u64 {
    u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

/// The zenoh declarations that must live as long as the run.
struct Declared {
    _subscribers: Vec<Subscriber<()>>,
    _token_watchers: Vec<Subscriber<()>>,
    _queryables: Vec<Queryable<()>>,
    _token: Option<LivelinessToken>,
}

/// Runs `node` on `session` until it finishes, `options.stop` is set or its duration
/// has passed; returns the node (for its summary) and what the driver counted.
pub fn run_node<N: Node + Send + 'static>(
    session: &zenoh::Session,
    node: N,
    options: &RunOptions,
) -> Result<(N, RunCounters), RunError> {
    run_node_with(session, node, options, |_| {})
}

/// [`run_node`], calling `after_input` after every input under the node's lock (for the
/// process to log what the node noted).
pub fn run_node_with<N: Node + Send + 'static>(
    session: &zenoh::Session,
    node: N,
    options: &RunOptions,
    after_input: impl FnMut(&mut N) + Send + 'static,
) -> Result<(N, RunCounters), RunError> {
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
                publisher_qos(publication.traffic, options.pacing),
                encoding,
            )
            .context_zenoh(format!("declaring the publisher on {}", publication.key))?,
        );
    }
    let shared = Arc::new(Mutex::new(Shared {
        node,
        outbox: ZenohOutbox {
            publishers,
            pending: Vec::new(),
            send_failures: 0,
        },
        counters: RunCounters::default(),
        after_input: Box::new(after_input),
        stopped: false,
    }));
    let start = Instant::now();
    let query_ids = Arc::new(AtomicU64::new(0));
    let (queue_tx, queue_rx): (Option<SyncSender<Arrival>>, Option<Receiver<Arrival>>) =
        match options.delivery {
            Delivery::InCallback => (None, None),
            Delivery::Queued { depth } => {
                let (tx, rx) = sync_channel(depth.max(1));
                (Some(tx), Some(rx))
            }
        };
    let queue_full = Arc::new(AtomicU64::new(0));
    let hand_over = {
        let shared = Arc::clone(&shared);
        let query_ids = Arc::clone(&query_ids);
        let queue_full = Arc::clone(&queue_full);
        move |arrival: Arrival| match &queue_tx {
            None => deliver(&shared, start, arrival, &query_ids),
            Some(tx) => match tx.try_send(arrival) {
                Ok(()) | Err(TrySendError::Disconnected(_)) => {}
                Err(TrySendError::Full(_)) => {
                    queue_full.fetch_add(1, Ordering::Relaxed);
                }
            },
        }
    };
    let hand_over = Arc::new(hand_over);
    let declared = declare_all(session, &declarations, &hand_over)?;

    // The driver's thread: this one. Wake-ups, and the queue in Queued delivery.
    let ends_at = options.duration.map(|d| start + d);
    loop {
        if options.stop.load(Ordering::Relaxed) || ends_at.is_some_and(|at| Instant::now() >= at) {
            break;
        }
        let next_wake = {
            let guard = lock(&shared);
            if guard.node.finished() {
                break;
            }
            guard.node.next_wake_ns()
        };
        let now = elapsed_ns(start);
        let poll_ns = u64::try_from(options.poll.as_nanos()).unwrap_or(u64::MAX);
        let until = next_wake
            .unwrap_or(u64::MAX)
            .min(now.saturating_add(poll_ns));
        let spin_ns = u64::try_from(options.spin.as_nanos()).unwrap_or(0);
        if until > now {
            let sleep_until = until.saturating_sub(spin_ns);
            let wait = Duration::from_nanos(sleep_until.saturating_sub(now));
            if let Some(rx) = &queue_rx {
                match rx.recv_timeout(wait) {
                    Ok(arrival) => {
                        deliver(&shared, start, arrival, &query_ids);
                        continue;
                    }
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            } else if !wait.is_zero() {
                std::thread::sleep(wait);
            }
            while elapsed_ns(start) < until {
                std::hint::spin_loop();
            }
        }
        if next_wake.is_some_and(|at| elapsed_ns(start) >= at) {
            let mut guard = lock(&shared);
            let Shared {
                node,
                outbox,
                counters,
                after_input,
                ..
            } = &mut *guard;
            counters.wakes += 1;
            node.handle(elapsed_ns(start), Input::Wake, outbox);
            counters.send_failures = outbox.send_failures;
            after_input(node);
        }
    }
    let finished_by_itself = lock(&shared).node.finished();
    // Nothing is handled from here on: the callbacks see the node finished, or stopped.
    {
        let mut guard = lock(&shared);
        let Shared {
            node,
            outbox,
            counters,
            after_input,
            stopped,
        } = &mut *guard;
        *stopped = true;
        node.stop(elapsed_ns(start), outbox);
        counters.send_failures = outbox.send_failures;
        after_input(node);
    }
    if finished_by_itself && let Some((key, within)) = &options.linger {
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
    let mut counters = shared.counters;
    counters.queue_full = queue_full.load(Ordering::Relaxed);
    Ok((shared.node, counters))
}

fn declare_all<F>(
    session: &zenoh::Session,
    declarations: &Declarations,
    hand_over: &Arc<F>,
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
                .callback(move |sample| hand_over(Arrival::Message(SubscriptionId(index), sample)))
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
        queryables.push(
            session
                .declare_queryable(key.clone())
                .callback(move |query| {
                    hand_over(Arrival::Query(
                        QueryableId(index),
                        query,
                        Arc::clone(&own_key),
                    ))
                })
                .wait()
                .context_zenoh(format!("declaring the queryable on {key}"))?,
        );
    }
    // The token last, so whoever waits for it finds every subscriber in place.
    let token = match &declarations.token {
        Some(key) => Some(
            session
                .liveliness()
                .declare_token(key.clone())
                .wait()
                .context_zenoh(format!("declaring the liveliness token {key}"))?,
        ),
        None => None,
    };
    Ok(Declared {
        _subscribers: subscribers,
        _token_watchers: token_watchers,
        _queryables: queryables,
        _token: token,
    })
}
