//! The contract between a node and the driver that runs it.
//!
//! A node is one role's logic (joint agent, plant, supervisor) as a state machine: it
//! takes an input (a message on a key, a liveliness token appearing or going, a query,
//! a wake-up of its clock) with the time as an argument and writes what to send into an
//! [`Outbox`]. No thread, socket, clock or zenoh inside, so the same node runs in its
//! process over Zenoh (`zenoh-driver`) and, with other nodes, in one process in memory
//! (deterministic tests, scenarios and reports). The pattern of quinn-proto under quinn.
//!
//! What a node sends, subscribes to, watches and answers is fixed when it starts
//! ([`Declarations`]), so a driver declares its publishers (with their QoS) and
//! subscribers once and the control path publishes by index, without allocating.

use serde::{Deserialize, Serialize};

/// Kinds of traffic. Each has its own priority and congestion control on the transport
/// (`zenoh_driver::qos` has the table); a driver in memory may delay or drop each kind
/// on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Traffic {
    /// Sensor samples, motor commands, setpoints.
    Control,
    /// Supervisor commands (e-stop, reset, protective stop).
    SafetyCommand,
    /// Joint state reports and JSON status.
    Telemetry,
    /// Plant ground truth.
    Truth,
}

/// How a payload is encoded, announced with it so tools can tell them apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PayloadEncoding {
    /// The versioned postcard envelope of [`crate::wire`].
    Wire,
    /// A JSON document (status, info, replies).
    Json,
}

/// One key a node publishes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Publication {
    pub key: String,
    pub traffic: Traffic,
    pub encoding: PayloadEncoding,
}

/// An index into [`Declarations::publications`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PublicationId(pub usize);

/// An index into [`Declarations::subscriptions`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SubscriptionId(pub usize);

/// An index into [`Declarations::queryables`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct QueryableId(pub usize);

/// A query being answered; the driver's own number, echoed in [`Outbox::reply`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct QueryId(pub u64);

/// Everything a node sends, receives and answers, fixed for its life.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Declarations {
    /// Keys the node publishes on; [`PublicationId`] indexes this list.
    pub publications: Vec<Publication>,
    /// Key expressions (with `*` / `**`) the node receives; [`SubscriptionId`] indexes it.
    pub subscriptions: Vec<String>,
    /// Liveliness key expressions the node watches (tokens appearing and going).
    pub watched_tokens: Vec<String>,
    /// The node's own liveliness token, held while it runs.
    pub token: Option<String>,
    /// Keys the node answers queries on; [`QueryableId`] indexes this list.
    pub queryables: Vec<String>,
    /// Publications whose subscribers the node wants to hear about
    /// ([`Input::Matching`]): whether anything subscribes to them yet.
    pub watch_matching: Vec<PublicationId>,
    /// Publications that must reach a subscriber before the node is announced: a driver
    /// whose routes form over time (a peer mesh) declares [`Self::token`] only once each
    /// of them has one, since whoever waits for the token then sends to the node and
    /// expects its answers (the lockstep supervisor's setpoints and the agents' state
    /// reports). The in-memory driver connects everything at once.
    pub announce_after: Vec<PublicationId>,
}

/// One thing that happened to a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input<'a> {
    /// A message arrived on `key`, matched by `subscription`.
    Message {
        subscription: SubscriptionId,
        key: &'a str,
        payload: &'a [u8],
    },
    /// A liveliness token on `key` appeared (`alive`) or went.
    Token { key: &'a str, alive: bool },
    /// A query on one of the node's queryables; answered with [`Outbox::reply`].
    Query {
        queryable: QueryableId,
        id: QueryId,
        payload: &'a [u8],
    },
    /// Whether anything subscribes to `publication` (one of
    /// [`Declarations::watch_matching`]): said once at the start and on every change.
    Matching {
        publication: PublicationId,
        matching: bool,
    },
    /// The node's clock: the time it asked for with [`Node::next_wake_ns`] has come.
    Wake,
}

/// Where a node puts what it sends. The driver publishes (or, in memory, delivers).
pub trait Outbox {
    /// Publishes `payload` on a declared key.
    fn publish(&mut self, publication: PublicationId, payload: &[u8]);
    /// Answers the query `query` (one reply each).
    fn reply(&mut self, query: QueryId, payload: &[u8]);
    /// Sets the standing answer of `queryable`: from now on the driver may answer its
    /// queries with `payload` itself, off the node's loop, without an [`Input::Query`].
    /// A driver that keeps no standing answers ignores it, and the node, which must
    /// still answer [`Input::Query`] on that queryable, answers the same.
    fn set_answer(&mut self, queryable: QueryableId, payload: &[u8]) {
        let _ = (queryable, payload);
    }
}

/// A role's logic, driven by inputs; see the module documentation.
pub trait Node {
    /// What the node sends, receives and answers; called once, before the first input.
    fn declarations(&self) -> Declarations;
    /// Handles one input at `now_ns` (the driver's clock: nanoseconds on a monotonic
    /// clock in real time, simulated time in memory).
    fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox);
    /// When the node next needs [`Input::Wake`], on the driver's clock (`None`: only
    /// when something arrives).
    fn next_wake_ns(&self) -> Option<u64>;
    /// Whether the node has finished its run (its duration reached, or a fault it does
    /// not survive); the driver then stops feeding it.
    fn finished(&self) -> bool;
    /// The driver ends the run (the node finished, or the process is stopping): the
    /// node's last word, e.g. its final status or a zero torque. Nothing arrives after.
    fn stop(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        let _ = (now_ns, out);
    }
}

/// An [`Outbox`] that keeps what was sent, for tests and in-memory drivers.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Recorded {
    pub published: Vec<(PublicationId, Vec<u8>)>,
    pub replies: Vec<(QueryId, Vec<u8>)>,
    pub answers: Vec<(QueryableId, Vec<u8>)>,
}

impl Outbox for Recorded {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        self.published.push((publication, payload.to_vec()));
    }

    fn reply(&mut self, query: QueryId, payload: &[u8]) {
        self.replies.push((query, payload.to_vec()));
    }

    fn set_answer(&mut self, queryable: QueryableId, payload: &[u8]) {
        self.answers.push((queryable, payload.to_vec()));
    }
}

/// Whether `key` matches the key expression `expr` (zenoh's rules for the subset this
/// system uses: chunks split on `/`, `*` matches one chunk, `**` zero or more).
pub fn key_matches(expr: &str, key: &str) -> bool {
    fn matches(expr: &[&str], key: &[&str]) -> bool {
        match (expr.split_first(), key.split_first()) {
            (None, None) => true,
            (Some((&"**", rest)), _) => {
                matches(rest, key) || key.split_first().is_some_and(|(_, k)| matches(expr, k))
            }
            (Some((e, erest)), Some((k, krest))) => (*e == "*" || e == k) && matches(erest, krest),
            _ => false,
        }
    }
    let expr: Vec<&str> = expr.split('/').collect();
    let key: Vec<&str> = key.split('/').collect();
    matches(&expr, &key)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_expressions_match_as_zenoh_matches_them() {
        assert!(key_matches("rehabexos/*/command", "rehabexos/J1/command"));
        assert!(!key_matches("rehabexos/*/command", "rehabexos/J1/sensor"));
        assert!(!key_matches("rehabexos/*/command", "rehabexos/a/b/command"));
        assert!(key_matches("rehabexos/**", "rehabexos/plant/truth/J3"));
        assert!(key_matches("rehabexos/**", "rehabexos"));
        assert!(key_matches("rehabexos/**/J3", "rehabexos/plant/truth/J3"));
        assert!(key_matches("rehabexos/J1/sensor", "rehabexos/J1/sensor"));
        assert!(!key_matches("rehabexos/J1/sensor", "rehabexos/J1/sensor/x"));
        assert!(!key_matches("rehabexos/alive/*", "other/alive/J1"));
    }
}
