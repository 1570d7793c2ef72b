//! The in-memory driver: several nodes (`protocol::node::Node`) in one process, on one
//! simulated clock, with no thread and no network. Messages go from a publication to
//! every subscription whose key expression matches it, after the latency of their
//! traffic; each link can lose messages or stall. Runs are deterministic: events at the
//! same instant are handled in the order they were made, and the loss draws come from
//! a seeded generator.
//!
//! A link delivers in order, as a TCP link (or a relay on one) does: a message never
//! overtakes one sent before it from the same node to the same node with the same
//! traffic, so when a latency drops the backlog comes out at once, behind the last
//! delayed message. A [`LinkFault`] scripts one link over a window of simulated time
//! ([`InMemoryDriver::fault_link`]): the messages on some keys from one node to another
//! that are published in the window take longer, or all but every n-th are lost.
//!
//! This is the driver of the scenarios, the reports and most system tests: the real
//! nodes, wired as the processes are, without the processes.

use std::any::Any;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};

use protocol::node::{
    Declarations, Input, Node, Outbox, PublicationId, QueryId, QueryableId, SubscriptionId,
    Traffic, key_matches,
};

/// A node the driver can hand back by its type ([`InMemoryDriver::node`]).
pub trait DrivenNode: Node + Any {}

impl<T: Node + Any> DrivenNode for T {}

/// What happens to the messages of one kind of traffic between two nodes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LinkBehaviour {
    /// Delay from the publish to the delivery.
    pub latency_ns: u64,
    /// Probability that a message is lost, 0 to 1.
    pub loss: f64,
}

/// What happens, over a window of simulated time, to the messages of one link that match
/// a key expression ([`InMemoryDriver::fault_link`]): a delay, or the loss of all but
/// every n-th. Judged when a message is published, as a relay holding or dropping it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkFault {
    /// The window, by publish time: `[from_ns, until_ns)`.
    pub from_ns: u64,
    pub until_ns: u64,
    /// Added to the link's latency.
    pub extra_latency_ns: u64,
    /// A further latency per message, drawn uniformly from `[0, jitter_ns]` (the
    /// driver's seeded generator): a loaded relay or machine. The link stays in order,
    /// so a message held long holds the ones behind it, which then come out together.
    pub jitter_ns: u64,
    /// Of the messages published in the window, only the first, the `n + 1`-th, the
    /// `2n + 1`-th, ... are delivered and the others are lost (0 or 1: none lost).
    pub deliver_every: u64,
}

/// A [`LinkFault`] on the messages from `from` to `to` on keys matching `key_expr`.
#[derive(Debug, Clone)]
struct ScriptedFault {
    from: NodeIndex,
    to: NodeIndex,
    key_expr: String,
    fault: LinkFault,
    /// Messages it has judged so far (for `deliver_every`).
    seen: u64,
}

/// A window of simulated time in which a node receives nothing and is not woken (a hung
/// process, or its link stalled): what arrives meanwhile is delivered when it ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    pub from_ns: u64,
    pub until_ns: u64,
}

/// A node by its index in the driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeIndex(pub usize);

/// Counts of what the driver did, for tests to check their set-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriverCounters {
    pub delivered: u64,
    pub lost: u64,
    pub wakes: u64,
    pub token_events: u64,
    /// Messages a [`LinkFault`] dropped (not in `lost`, which counts the random loss).
    pub dropped_by_faults: u64,
}

struct Slot {
    name: String,
    node: Box<dyn DrivenNode>,
    declarations: Declarations,
    /// Per publication: the (node, subscription) pairs it reaches.
    routes: Vec<Vec<(NodeIndex, SubscriptionId)>>,
    stalls: Vec<Stall>,
    alive: bool,
    /// The wake-up that is pending, so a node has at most one in the queue.
    wake_at_ns: Option<u64>,
}

enum Event {
    Deliver {
        to: NodeIndex,
        subscription: SubscriptionId,
        key: String,
        payload: Vec<u8>,
    },
    Token {
        to: NodeIndex,
        key: String,
        alive: bool,
    },
    Wake {
        node: NodeIndex,
    },
}

/// The outbox of one `handle` call: kept, then routed once the call returns.
#[derive(Default)]
struct Collected {
    published: Vec<(PublicationId, Vec<u8>)>,
    replies: Vec<(QueryId, Vec<u8>)>,
}

impl Outbox for Collected {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        self.published.push((publication, payload.to_vec()));
    }

    fn reply(&mut self, query: QueryId, payload: &[u8]) {
        self.replies.push((query, payload.to_vec()));
    }
}

/// A message seen on the bus, for tests and recorders.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Observed {
    pub at_ns: u64,
    pub from: String,
    pub key: String,
    pub payload: Vec<u8>,
}

/// Several nodes on one simulated clock; see the module documentation.
pub struct InMemoryDriver {
    slots: Vec<Slot>,
    queue: BinaryHeap<Reverse<(u64, u64)>>,
    events: BTreeMap<u64, Event>,
    next_seq: u64,
    now_ns: u64,
    links: BTreeMap<(Option<NodeIndex>, Option<NodeIndex>, Traffic), LinkBehaviour>,
    faults: Vec<ScriptedFault>,
    /// Per link: when its last message is delivered (a later one may not come sooner).
    link_clear_ns: BTreeMap<(NodeIndex, NodeIndex, Traffic), u64>,
    rng_state: u64,
    next_query: u64,
    observers: Vec<(String, Vec<Observed>)>,
    started: bool,
    pub counters: DriverCounters,
}

impl std::fmt::Debug for InMemoryDriver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InMemoryDriver")
            .field(
                "nodes",
                &self.slots.iter().map(|s| &s.name).collect::<Vec<_>>(),
            )
            .field("now_ns", &self.now_ns)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl InMemoryDriver {
    /// An empty driver; `seed` drives the loss draws.
    pub fn new(seed: u64) -> Self {
        Self {
            slots: Vec::new(),
            queue: BinaryHeap::new(),
            events: BTreeMap::new(),
            next_seq: 0,
            now_ns: 0,
            links: BTreeMap::new(),
            faults: Vec::new(),
            link_clear_ns: BTreeMap::new(),
            rng_state: seed,
            next_query: 0,
            observers: Vec::new(),
            started: false,
            counters: DriverCounters::default(),
        }
    }

    /// Adds a node; all nodes must be added before the first [`InMemoryDriver::run_until`].
    pub fn add(&mut self, name: &str, node: Box<dyn DrivenNode>) -> NodeIndex {
        let declarations = node.declarations();
        self.slots.push(Slot {
            name: name.to_owned(),
            node,
            declarations,
            routes: Vec::new(),
            stalls: Vec::new(),
            alive: true,
            wake_at_ns: None,
        });
        NodeIndex(self.slots.len() - 1)
    }

    /// Sets the behaviour of `traffic` from `from` to `to` (`None`: any node). The most
    /// specific setting wins: both ends, then the sender's, then the receiver's, then any.
    pub fn set_link(
        &mut self,
        from: Option<NodeIndex>,
        to: Option<NodeIndex>,
        traffic: Traffic,
        behaviour: LinkBehaviour,
    ) {
        self.links.insert((from, to, traffic), behaviour);
    }

    /// Scripts `fault` on the messages from `from` to `to` on keys matching `key_expr`
    /// (on top of the link's [`LinkBehaviour`]). Several faults may cover one message:
    /// their latencies add up, and it is lost if any of them drops it.
    pub fn fault_link(&mut self, from: NodeIndex, to: NodeIndex, key_expr: &str, fault: LinkFault) {
        self.faults.push(ScriptedFault {
            from,
            to,
            key_expr: key_expr.to_owned(),
            fault,
            seen: 0,
        });
    }

    /// Makes `node` deaf and asleep in `stall`.
    pub fn stall(&mut self, node: NodeIndex, stall: Stall) {
        self.slots[node.0].stalls.push(stall);
    }

    /// Keeps every message published on keys matching `expr` (see [`Self::observed`]).
    pub fn observe(&mut self, expr: &str) {
        self.observers.push((expr.to_owned(), Vec::new()));
    }

    /// The messages kept by [`Self::observe`]`(expr)`.
    pub fn observed(&self, expr: &str) -> &[Observed] {
        self.observers
            .iter()
            .find(|(e, _)| e == expr)
            .map_or(&[], |(_, seen)| seen.as_slice())
    }

    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// The node at `index` as its own type (`None` if it is another type).
    pub fn node<T: Any>(&self, index: NodeIndex) -> Option<&T> {
        let node: &dyn Any = self.slots[index.0].node.as_ref();
        node.downcast_ref()
    }

    /// The node at `index` as its own type, mutably.
    pub fn node_mut<T: Any>(&mut self, index: NodeIndex) -> Option<&mut T> {
        let node: &mut dyn Any = self.slots[index.0].node.as_mut();
        node.downcast_mut()
    }

    /// Whether the node at `index` still runs (not killed, not finished).
    pub fn is_running(&self, index: NodeIndex) -> bool {
        let slot = &self.slots[index.0];
        slot.alive && !slot.node.finished()
    }

    fn push(&mut self, at_ns: u64, event: Event) {
        let seq = self.next_seq;
        self.next_seq += 1;
        self.events.insert(seq, event);
        self.queue.push(Reverse((at_ns, seq)));
    }

    fn start(&mut self) {
        self.started = true;
        for from in 0..self.slots.len() {
            let routes = self.slots[from]
                .declarations
                .publications
                .iter()
                .map(|publication| {
                    let mut reached = Vec::new();
                    for (to, slot) in self.slots.iter().enumerate() {
                        for (s, expr) in slot.declarations.subscriptions.iter().enumerate() {
                            if key_matches(expr, &publication.key) {
                                reached.push((NodeIndex(to), SubscriptionId(s)));
                            }
                        }
                    }
                    reached
                })
                .collect();
            self.slots[from].routes = routes;
        }
        for holder in 0..self.slots.len() {
            if let Some(token) = self.slots[holder].declarations.token.clone() {
                self.announce_token(&token, true);
            }
        }
        for node in 0..self.slots.len() {
            self.schedule_wake(NodeIndex(node));
        }
    }

    fn announce_token(&mut self, token: &str, alive: bool) {
        for to in 0..self.slots.len() {
            let watches = self.slots[to]
                .declarations
                .watched_tokens
                .iter()
                .any(|expr| key_matches(expr, token));
            if watches && self.slots[to].alive {
                let at = self.now_ns;
                self.push(
                    at,
                    Event::Token {
                        to: NodeIndex(to),
                        key: token.to_owned(),
                        alive,
                    },
                );
            }
        }
    }

    fn schedule_wake(&mut self, node: NodeIndex) {
        let slot = &self.slots[node.0];
        if !slot.alive || slot.node.finished() {
            return;
        }
        let Some(at) = slot.node.next_wake_ns() else {
            return;
        };
        let at = at.max(self.now_ns);
        if slot.wake_at_ns.is_some_and(|pending| pending <= at) {
            return;
        }
        self.slots[node.0].wake_at_ns = Some(at);
        self.push(at, Event::Wake { node });
    }

    fn behaviour(&self, from: NodeIndex, to: NodeIndex, traffic: Traffic) -> LinkBehaviour {
        [
            (Some(from), Some(to)),
            (Some(from), None),
            (None, Some(to)),
            (None, None),
        ]
        .iter()
        .find_map(|(f, t)| self.links.get(&(*f, *t, traffic)).copied())
        .unwrap_or_default()
    }

    /// A uniform draw in [0, 1) (SplitMix64).
    fn draw(&mut self) -> f64 {
        self.rng_state = self.rng_state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.rng_state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    fn route(&mut self, from: NodeIndex, collected: Collected) {
        for (publication, payload) in collected.published {
            let Some(declared) = self.slots[from.0]
                .declarations
                .publications
                .get(publication.0)
                .cloned()
            else {
                continue;
            };
            let now = self.now_ns;
            for (expr, seen) in &mut self.observers {
                if key_matches(expr, &declared.key) {
                    seen.push(Observed {
                        at_ns: now,
                        from: self.slots[from.0].name.clone(),
                        key: declared.key.clone(),
                        payload: payload.clone(),
                    });
                }
            }
            let routes = self.slots[from.0].routes[publication.0].clone();
            for (to, subscription) in routes {
                let link = self.behaviour(from, to, declared.traffic);
                if link.loss > 0.0 && self.draw() < link.loss {
                    self.counters.lost += 1;
                    continue;
                }
                let Some(extra_latency_ns) = self.judge_faults(from, to, &declared.key) else {
                    self.counters.dropped_by_faults += 1;
                    continue;
                };
                // In order on the link: never before the message sent before it.
                let clear = self
                    .link_clear_ns
                    .entry((from, to, declared.traffic))
                    .or_insert(0);
                let at = (now + link.latency_ns + extra_latency_ns).max(*clear);
                *clear = at;
                self.push(
                    at,
                    Event::Deliver {
                        to,
                        subscription,
                        key: declared.key.clone(),
                        payload: payload.clone(),
                    },
                );
            }
        }
    }

    /// What the scripted faults do to a message on `key` from `from` to `to` published
    /// now: `None` if one drops it, else the latency they add.
    fn judge_faults(&mut self, from: NodeIndex, to: NodeIndex, key: &str) -> Option<u64> {
        let now = self.now_ns;
        let mut extra_ns = 0u64;
        let mut jitter_ns = 0u64;
        let mut delivered = true;
        for scripted in &mut self.faults {
            let fault = scripted.fault;
            if scripted.from != from
                || scripted.to != to
                || now < fault.from_ns
                || now >= fault.until_ns
                || !key_matches(&scripted.key_expr, key)
            {
                continue;
            }
            let nth = scripted.seen;
            scripted.seen += 1;
            if fault.deliver_every > 1 && !nth.is_multiple_of(fault.deliver_every) {
                delivered = false;
            }
            extra_ns = extra_ns.saturating_add(fault.extra_latency_ns);
            jitter_ns = jitter_ns.saturating_add(fault.jitter_ns);
        }
        if delivered && jitter_ns > 0 {
            // Drawn only for jittered links, so the other runs' draws stay as they were.
            let drawn = (self.draw() * jitter_ns as f64) as u64;
            extra_ns = extra_ns.saturating_add(drawn);
        }
        delivered.then_some(extra_ns)
    }

    /// The end of the stall `node` is in at `at_ns`, if any.
    fn stalled_until(&self, node: NodeIndex, at_ns: u64) -> Option<u64> {
        self.slots[node.0]
            .stalls
            .iter()
            .find(|s| s.from_ns <= at_ns && at_ns < s.until_ns)
            .map(|s| s.until_ns)
    }

    /// Handles every event up to and including `until_ns` (or until every node has
    /// finished); returns the simulated time reached.
    pub fn run_until(&mut self, until_ns: u64) -> u64 {
        while self.step(until_ns).is_some() {}
        self.now_ns
    }

    /// Handles the next event if it is due by `until_ns` and some node still runs;
    /// returns the node that handled it (`Some` also for an event that was dropped or
    /// held). Drive the run one event at a time with it to read a node between inputs.
    pub fn step(&mut self, until_ns: u64) -> Option<NodeIndex> {
        if !self.started {
            self.start();
        }
        if self.slots.iter().all(|s| !s.alive || s.node.finished()) {
            return None;
        }
        let Reverse((at, seq)) = self.queue.peek().copied()?;
        if at > until_ns {
            return None;
        }
        self.queue.pop();
        let event = self.events.remove(&seq)?;
        let to = match &event {
            Event::Deliver { to, .. } | Event::Token { to, .. } => *to,
            Event::Wake { node } => *node,
        };
        if let Event::Wake { .. } = event {
            if self.slots[to.0].wake_at_ns != Some(at) {
                return Some(to); // superseded by an earlier wake-up
            }
            self.slots[to.0].wake_at_ns = None;
        }
        if !self.slots[to.0].alive || self.slots[to.0].node.finished() {
            return Some(to);
        }
        if let Some(end) = self.stalled_until(to, at) {
            // Held until the stall ends, in the order it came.
            if matches!(event, Event::Wake { .. }) {
                self.slots[to.0].wake_at_ns = Some(end);
                self.push(end, Event::Wake { node: to });
            } else {
                self.push(end, event);
            }
            return Some(to);
        }
        self.now_ns = at;
        let mut collected = Collected::default();
        let slot = &mut self.slots[to.0];
        match &event {
            Event::Deliver {
                subscription,
                key,
                payload,
                ..
            } => {
                self.counters.delivered += 1;
                slot.node.handle(
                    at,
                    Input::Message {
                        subscription: *subscription,
                        key,
                        payload,
                    },
                    &mut collected,
                );
            }
            Event::Token { key, alive, .. } => {
                self.counters.token_events += 1;
                slot.node
                    .handle(at, Input::Token { key, alive: *alive }, &mut collected);
            }
            Event::Wake { .. } => {
                self.counters.wakes += 1;
                slot.node.handle(at, Input::Wake, &mut collected);
            }
        }
        self.route(to, collected);
        self.schedule_wake(to);
        Some(to)
    }

    /// When the next event is due, if any.
    pub fn next_event_ns(&self) -> Option<u64> {
        self.queue.peek().map(|Reverse((at, _))| *at)
    }

    /// Kills `node` as `kill -9` would: it handles nothing more and its token goes.
    pub fn kill(&mut self, node: NodeIndex) {
        if !self.slots[node.0].alive {
            return;
        }
        self.slots[node.0].alive = false;
        if let Some(token) = self.slots[node.0].declarations.token.clone() {
            self.announce_token(&token, false);
        }
    }

    /// Sends a query to the queryable of `node` on `key`, now, and returns the replies
    /// (queries are answered at once: they cost no simulated time).
    pub fn query(&mut self, node: NodeIndex, key: &str, payload: &[u8]) -> Vec<Vec<u8>> {
        if !self.started {
            self.start();
        }
        let Some(queryable) = self.slots[node.0]
            .declarations
            .queryables
            .iter()
            .position(|q| q == key)
        else {
            return Vec::new();
        };
        if !self.slots[node.0].alive {
            return Vec::new();
        }
        let id = QueryId(self.next_query);
        self.next_query += 1;
        let mut collected = Collected::default();
        let now = self.now_ns;
        self.slots[node.0].node.handle(
            now,
            Input::Query {
                queryable: QueryableId(queryable),
                id,
                payload,
            },
            &mut collected,
        );
        let replies = std::mem::take(&mut collected.replies)
            .into_iter()
            .filter(|(q, _)| *q == id)
            .map(|(_, payload)| payload)
            .collect();
        self.route(node, collected);
        self.schedule_wake(node);
        replies
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use protocol::node::{PayloadEncoding, Publication};

    use super::*;

    const PERIOD_NS: u64 = 1_000_000;

    /// Publishes its count on `t/ping` every period; counts the answers on `t/pong`;
    /// watches the other's token.
    #[derive(Default)]
    struct Pinger {
        sent: u64,
        answers: Vec<(u64, u64)>,
        echo_alive: Option<bool>,
        next_ns: u64,
        limit: u64,
    }

    impl Node for Pinger {
        fn declarations(&self) -> Declarations {
            Declarations {
                publications: vec![Publication {
                    key: "t/ping".into(),
                    traffic: Traffic::Control,
                    encoding: PayloadEncoding::Wire,
                }],
                subscriptions: vec!["t/pong".into()],
                watched_tokens: vec!["t/alive/*".into()],
                token: Some("t/alive/pinger".into()),
                queryables: vec!["t/info".into()],
                watch_matching: Vec::new(),
                announce_after: Vec::new(),
            }
        }

        fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
            match input {
                Input::Wake if self.sent < self.limit => {
                    out.publish(PublicationId(0), &self.sent.to_le_bytes());
                    self.sent += 1;
                    self.next_ns = now_ns + PERIOD_NS;
                }
                Input::Wake => {}
                Input::Message { payload, .. } => {
                    let n = u64::from_le_bytes(payload.try_into().unwrap());
                    self.answers.push((now_ns, n));
                }
                Input::Token {
                    key: "t/alive/echo",
                    alive,
                } => {
                    self.echo_alive = Some(alive);
                }
                Input::Token { .. } => {}
                Input::Query { id, .. } => out.reply(id, &self.sent.to_le_bytes()),
                Input::Matching { .. } => {}
            }
        }

        fn next_wake_ns(&self) -> Option<u64> {
            (self.sent < self.limit).then_some(self.next_ns)
        }

        fn finished(&self) -> bool {
            self.answers.len() as u64 >= self.limit
        }
    }

    /// Answers every ping at once.
    struct Echo;

    impl Node for Echo {
        fn declarations(&self) -> Declarations {
            Declarations {
                publications: vec![Publication {
                    key: "t/pong".into(),
                    traffic: Traffic::Control,
                    encoding: PayloadEncoding::Wire,
                }],
                subscriptions: vec!["t/*".into()],
                token: Some("t/alive/echo".into()),
                ..Declarations::default()
            }
        }

        fn handle(&mut self, _now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
            if let Input::Message {
                key: "t/ping",
                payload,
                ..
            } = input
            {
                out.publish(PublicationId(0), payload);
            }
        }

        fn next_wake_ns(&self) -> Option<u64> {
            None
        }

        fn finished(&self) -> bool {
            false
        }
    }

    fn pair(limit: u64) -> (InMemoryDriver, NodeIndex, NodeIndex) {
        let mut driver = InMemoryDriver::new(7);
        let pinger = driver.add(
            "pinger",
            Box::new(Pinger {
                limit,
                ..Pinger::default()
            }),
        );
        let echo = driver.add("echo", Box::new(Echo));
        (driver, pinger, echo)
    }

    fn answers(driver: &InMemoryDriver, pinger: NodeIndex) -> Vec<(u64, u64)> {
        driver.node::<Pinger>(pinger).unwrap().answers.clone()
    }

    #[test]
    fn messages_reach_matching_subscriptions_after_their_latency() {
        let (mut driver, pinger, echo) = pair(5);
        driver.set_link(
            None,
            None,
            Traffic::Control,
            LinkBehaviour {
                latency_ns: 100_000,
                loss: 0.0,
            },
        );
        driver.observe("t/**");
        driver.run_until(10 * PERIOD_NS);
        // Each ping out at k ms, back 2 x 100 us later; the pinger's own ping does not
        // reach it (it subscribes t/pong only), the echo's t/* sees both keys.
        let expected: Vec<(u64, u64)> = (0..5).map(|k| (k * PERIOD_NS + 200_000, k)).collect();
        assert_eq!(answers(&driver, pinger), expected);
        assert_eq!(driver.observed("t/**").len(), 10);
        assert_eq!(
            driver.node::<Pinger>(pinger).unwrap().echo_alive,
            Some(true)
        );
        assert!(
            driver.node::<Echo>(pinger).is_none(),
            "typed access checks the type"
        );
        assert!(driver.is_running(echo));
        assert!(
            !driver.is_running(pinger),
            "the pinger finished at its 5th answer"
        );
    }

    #[test]
    fn loss_is_seeded_and_a_run_repeats_exactly() {
        let run = || {
            let (mut driver, pinger, _) = pair(1000);
            driver.set_link(
                None,
                None,
                Traffic::Control,
                LinkBehaviour {
                    latency_ns: 0,
                    loss: 0.25,
                },
            );
            driver.observe("t/pong");
            driver.run_until(2000 * PERIOD_NS);
            let pongs = driver.observed("t/pong").len() as u64;
            (answers(&driver, pinger), driver.counters, pongs)
        };
        let (first, counters, pongs) = run();
        let (second, again, _) = run();
        assert_eq!(first, second);
        assert_eq!(counters, again);
        // Two links of 25 % loss: about 56 % of the pings come back.
        let back = first.len() as f64 / 1000.0;
        assert!((0.50..0.62).contains(&back), "{back}");
        assert!(
            (700..800).contains(&pongs),
            "{pongs} of 1000 pings reached the echo"
        );
        // Every ping goes to the echo; every pong to the pinger and to the echo (t/*).
        assert_eq!(counters.lost + counters.delivered, 1000 + 2 * pongs);
    }

    #[test]
    fn a_stalled_node_gets_what_arrived_when_the_stall_ends() {
        let (mut driver, pinger, echo) = pair(10);
        driver.stall(
            echo,
            Stall {
                from_ns: 2 * PERIOD_NS + 1,
                until_ns: 5 * PERIOD_NS + 500_000,
            },
        );
        driver.run_until(20 * PERIOD_NS);
        let got = answers(&driver, pinger);
        assert_eq!(got.len(), 10, "nothing lost: held and delivered late");
        assert_eq!(got[2], (2 * PERIOD_NS, 2), "before the stall: at once");
        // Pings 3, 4 and 5 were held and come back in order when it ends.
        for k in 3..=5 {
            assert_eq!(got[k as usize], (5 * PERIOD_NS + 500_000, k));
        }
        assert_eq!(got[6], (6 * PERIOD_NS, 6));
    }

    #[test]
    fn a_delayed_link_delivers_in_order_and_releases_its_backlog_at_once() {
        let (mut driver, pinger, echo) = pair(10);
        // Pings 2, 3 and 4 take 3.5 ms more; the ones after may not overtake them.
        driver.fault_link(
            pinger,
            echo,
            "t/ping",
            LinkFault {
                from_ns: 2 * PERIOD_NS,
                until_ns: 5 * PERIOD_NS,
                extra_latency_ns: 3 * PERIOD_NS + 500_000,
                jitter_ns: 0,
                deliver_every: 0,
            },
        );
        driver.run_until(20 * PERIOD_NS);
        let got = answers(&driver, pinger);
        let expected: Vec<(u64, u64)> = [
            (0, 0),
            (PERIOD_NS, 1),
            (5 * PERIOD_NS + 500_000, 2),
            (6 * PERIOD_NS + 500_000, 3),
            (7 * PERIOD_NS + 500_000, 4),
            (7 * PERIOD_NS + 500_000, 5),
            (7 * PERIOD_NS + 500_000, 6),
            (7 * PERIOD_NS + 500_000, 7),
            (8 * PERIOD_NS, 8),
            (9 * PERIOD_NS, 9),
        ]
        .to_vec();
        assert_eq!(got, expected);
        assert_eq!(driver.counters.dropped_by_faults, 0);
    }

    #[test]
    fn a_lossy_link_delivers_every_nth_message_of_its_window() {
        let (mut driver, pinger, echo) = pair(30);
        driver.fault_link(
            pinger,
            echo,
            "t/*",
            LinkFault {
                from_ns: 10 * PERIOD_NS,
                until_ns: 20 * PERIOD_NS,
                extra_latency_ns: 0,
                jitter_ns: 0,
                deliver_every: 3,
            },
        );
        // The other direction and other links are not touched.
        driver.run_until(40 * PERIOD_NS);
        let got: Vec<u64> = answers(&driver, pinger).iter().map(|&(_, n)| n).collect();
        let expected: Vec<u64> = (0..30)
            .filter(|n| !(10..20).contains(n) || (n - 10) % 3 == 0)
            .collect();
        assert_eq!(got, expected);
        assert_eq!(driver.counters.dropped_by_faults, 6);
        assert_eq!(driver.counters.lost, 0);
    }

    #[test]
    fn a_killed_node_goes_silent_and_its_token_goes() {
        let (mut driver, pinger, echo) = pair(10);
        driver.run_until(3 * PERIOD_NS);
        driver.kill(echo);
        driver.run_until(20 * PERIOD_NS);
        assert_eq!(
            answers(&driver, pinger).len(),
            4,
            "pings 0..=3 answered, then none"
        );
        assert_eq!(
            driver.node::<Pinger>(pinger).unwrap().echo_alive,
            Some(false)
        );
        assert!(!driver.is_running(echo));
    }

    #[test]
    fn queries_are_answered_by_the_queryable_they_name() {
        let (mut driver, pinger, echo) = pair(10);
        driver.run_until(3 * PERIOD_NS);
        let replies = driver.query(pinger, "t/info", b"");
        assert_eq!(replies, vec![4u64.to_le_bytes().to_vec()]);
        assert!(driver.query(pinger, "t/other", b"").is_empty());
        assert!(driver.query(echo, "t/info", b"").is_empty());
    }
}
