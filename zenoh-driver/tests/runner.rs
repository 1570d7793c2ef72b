//! The Zenoh driver runs nodes over real sessions on loopback: messages reach the
//! subscriptions that match them, in both delivery modes; tokens are watched; queries
//! are answered with the node's reply; the run ends when the node finishes or is
//! stopped. Every wait has a deadline.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::node::{
    Declarations, Input, Node, Outbox, PayloadEncoding, Publication, PublicationId, QueryableId,
    SubscriptionId, Traffic,
};
use zenoh::Wait;
use zenoh_driver::runner::{
    Delivery, QueryHandler, RunError, RunOptions, RunReport, Spin, run_node, run_node_with,
};
use zenoh_driver::{Role, ZenohArgs, free_loopback_port};

const PERIOD_NS: u64 = 2_000_000;

/// Pings every period once the echo's token is seen; finishes after `limit` answers.
struct Pinger {
    prefix: String,
    sent: u64,
    answers: u64,
    limit: u64,
    echo_seen: bool,
    next_ns: u64,
    /// Answer times, ping out to pong in, for a sanity check.
    round_trips_ns: Vec<u64>,
    sent_at_ns: Vec<u64>,
}

impl Node for Pinger {
    fn declarations(&self) -> Declarations {
        let p = &self.prefix;
        Declarations {
            publications: vec![Publication {
                key: format!("{p}/ping"),
                traffic: Traffic::Control,
                encoding: PayloadEncoding::Wire,
            }],
            subscriptions: vec![format!("{p}/pong")],
            watched_tokens: vec![format!("{p}/alive/*")],
            token: Some(format!("{p}/alive/pinger")),
            queryables: vec![format!("{p}/pinger/info")],
            watch_matching: Vec::new(),
            announce_after: Vec::new(),
        }
    }

    fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        match input {
            Input::Wake if self.echo_seen => {
                out.publish(PublicationId(0), &self.sent.to_le_bytes());
                self.sent_at_ns.push(now_ns);
                self.sent += 1;
                self.next_ns = now_ns + PERIOD_NS;
            }
            Input::Wake => self.next_ns = now_ns + PERIOD_NS,
            Input::Message { payload, .. } => {
                let n = u64::from_le_bytes(payload.try_into().unwrap());
                if let Some(at) = self.sent_at_ns.get(n as usize) {
                    self.round_trips_ns.push(now_ns - at);
                }
                self.answers += 1;
            }
            Input::Token { key, alive } => {
                if key.ends_with("/alive/echo") {
                    self.echo_seen = alive;
                }
            }
            Input::Query { id, .. } => {
                out.reply(id, format!("{{\"sent\":{}}}", self.sent).as_bytes());
            }
            Input::Matching { .. } => {}
        }
    }

    fn next_wake_ns(&self) -> Option<u64> {
        Some(self.next_ns)
    }

    fn finished(&self) -> bool {
        self.answers >= self.limit
    }
}

/// Answers every ping with the same bytes.
struct Echo {
    prefix: String,
    echoed: u64,
}

impl Node for Echo {
    fn declarations(&self) -> Declarations {
        let p = &self.prefix;
        Declarations {
            publications: vec![Publication {
                key: format!("{p}/pong"),
                traffic: Traffic::Control,
                encoding: PayloadEncoding::Wire,
            }],
            subscriptions: vec![format!("{p}/ping")],
            token: Some(format!("{p}/alive/echo")),
            ..Declarations::default()
        }
    }

    fn handle(&mut self, _now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        if let Input::Message { payload, .. } = input {
            out.publish(PublicationId(0), payload);
            self.echoed += 1;
        }
    }

    fn next_wake_ns(&self) -> Option<u64> {
        None
    }

    fn finished(&self) -> bool {
        false
    }
}

fn sessions(test: &str) -> (zenoh::Session, zenoh::Session, String) {
    let port = free_loopback_port().unwrap();
    let prefix = format!("test-{}-{test}", std::process::id());
    let hub = ZenohArgs {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        prefix: prefix.clone(),
        ..ZenohArgs::default()
    };
    let member = ZenohArgs {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        prefix: prefix.clone(),
        ..ZenohArgs::default()
    };
    (
        hub.open(Role::Hub).unwrap(),
        member.open(Role::Member).unwrap(),
        prefix,
    )
}

/// A ping-pong of 50; the pinger's and the echo's reports.
fn ping_pong(
    test: &str,
    pacing: Pacing,
    delivery: Delivery,
    stamp_transit: bool,
) -> (RunReport, RunReport) {
    let (hub, member, prefix) = sessions(test);
    let stop_echo = Arc::new(AtomicBool::new(false));
    let mut echo_options = RunOptions::new(pacing, Arc::clone(&stop_echo));
    echo_options.delivery = delivery;
    echo_options.stamp_transit = stamp_transit;
    let echo = {
        let prefix = prefix.clone();
        thread::spawn(move || run_node(&member, Echo { prefix, echoed: 0 }, &echo_options).unwrap())
    };
    let stop = Arc::new(AtomicBool::new(false));
    let mut options = RunOptions::new(pacing, Arc::clone(&stop));
    options.delivery = delivery;
    options.stamp_transit = stamp_transit;
    let limit = 50;
    let pinger = Pinger {
        prefix: prefix.clone(),
        sent: 0,
        answers: 0,
        limit,
        echo_seen: false,
        next_ns: 0,
        round_trips_ns: Vec::new(),
        sent_at_ns: Vec::new(),
    };
    // A watchdog: the run must end by itself well before this.
    let watchdog = {
        let stop = Arc::clone(&stop);
        thread::spawn(move || {
            let until = Instant::now() + Duration::from_secs(20);
            while Instant::now() < until && !stop.load(Ordering::Relaxed) {
                thread::sleep(Duration::from_millis(20));
            }
            stop.store(true, Ordering::Relaxed);
        })
    };
    let started = Instant::now();
    let (pinger, report) = run_node(&hub, pinger, &options).unwrap();
    let counters = report.counters;
    let took = started.elapsed();
    stop.store(true, Ordering::Relaxed);
    stop_echo.store(true, Ordering::Relaxed);
    watchdog.join().unwrap();
    let (echo, echo_report) = echo.join().unwrap();
    assert_eq!(
        pinger.answers, limit,
        "the run ended at its limit, not by the watchdog ({took:?})"
    );
    assert!(echo.echoed >= limit);
    assert!(pinger.echo_seen, "the echo's token was seen");
    assert!(counters.wakes >= limit);
    assert!(counters.messages >= limit, "{counters:?}");
    assert_eq!(counters.send_failures, 0);
    assert!(pinger.round_trips_ns.iter().all(|&rt| rt < 1_000_000_000));
    (report, echo_report)
}

#[test]
fn a_node_answered_in_the_receive_callback_round_trips_in_real_time() {
    let (pinger, echo) = ping_pong("callback", Pacing::RealTime, Delivery::InCallback, false);
    // Unstamped: nothing timed.
    assert!(pinger.transit.is_empty() && pinger.transit_us().is_empty());
    assert!(echo.transit_us().is_empty());
}

#[test]
fn a_node_fed_through_the_queue_round_trips_in_lockstep() {
    ping_pong(
        "queued",
        Pacing::Lockstep,
        Delivery::Queued { depth: 64 },
        false,
    );
}

#[test]
fn stamped_puts_are_timed_per_subscription_on_arrival() {
    let (pinger, echo) = ping_pong("stamped", Pacing::RealTime, Delivery::InCallback, true);
    let pongs = pinger.transit_us();
    let (key, pong) = pongs.iter().next().expect("the pongs were timed");
    assert_eq!(pongs.len(), 1, "{pongs:?}");
    assert!(key.ends_with("/pong"), "{key}");
    // Every pong the pinger took was stamped.
    assert!(pong.count >= 50, "{pong:?}");
    let p50 = pong.p50_us.unwrap();
    assert!(p50.is_finite() && p50 > 0.0 && p50 < 1e6, "{pong:?}");
    assert_eq!(pinger.transit[0].stamped_ahead, 0);
    let pings = echo.transit_us();
    assert!(pings.keys().all(|k| k.ends_with("/ping")), "{pings:?}");
    assert!(pings.values().all(|s| s.count >= 50), "{pings:?}");
}

#[test]
fn delivery_in_the_callback_is_refused_in_lockstep() {
    let (hub, _member, prefix) = sessions("refused");
    let mut options = RunOptions::new(Pacing::Lockstep, Arc::new(AtomicBool::new(false)));
    options.delivery = Delivery::InCallback;
    let err = run_node(&hub, Echo { prefix, echoed: 0 }, &options)
        .err()
        .unwrap();
    assert!(err.to_string().contains("real time only"), "{err}");
}

#[test]
fn a_query_gets_the_nodes_reply() {
    let (hub, member, prefix) = sessions("query");
    let stop = Arc::new(AtomicBool::new(false));
    let options = RunOptions::new(Pacing::RealTime, Arc::clone(&stop));
    let runner = {
        let prefix = prefix.clone();
        thread::spawn(move || {
            let pinger = Pinger {
                prefix,
                sent: 0,
                answers: 0,
                limit: u64::MAX,
                echo_seen: false,
                next_ns: 0,
                round_trips_ns: Vec::new(),
                sent_at_ns: Vec::new(),
            };
            run_node(&hub, pinger, &options).unwrap()
        })
    };
    // Asked with a wildcard, as the zenoh tools ask every info at once: the reply goes
    // on the queryable's own key.
    let key = format!("{prefix}/*/info");
    let until = Instant::now() + Duration::from_secs(10);
    let mut answer = None;
    while answer.is_none() && Instant::now() < until {
        let replies = member
            .get(&key)
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        if let Ok(reply) = replies.recv()
            && let Ok(sample) = reply.result()
        {
            assert_eq!(sample.key_expr().as_str(), format!("{prefix}/pinger/info"));
            answer = Some(sample.payload().try_to_string().unwrap().to_string());
        }
    }
    stop.store(true, Ordering::Relaxed);
    let (_, report) = runner.join().unwrap();
    let counters = report.counters;
    assert_eq!(
        answer.as_deref(),
        Some("{\"sent\":0}"),
        "no echo, so no ping was sent"
    );
    assert!(counters.queries >= 1);
}

/// Watches its one publication's subscribers, sets a standing answer once it has seen
/// one, and finishes when asked to by `finish_after` wakes.
struct Probe {
    prefix: String,
    matching: Vec<bool>,
    /// Queries the node answered itself, readable during the run.
    queries: Arc<std::sync::atomic::AtomicU64>,
    wakes: u64,
    finish_after: u64,
}

impl Node for Probe {
    fn declarations(&self) -> Declarations {
        let p = &self.prefix;
        Declarations {
            publications: vec![Publication {
                key: format!("{p}/probe/out"),
                traffic: Traffic::Telemetry,
                encoding: PayloadEncoding::Wire,
            }],
            queryables: vec![format!("{p}/probe/info"), format!("{p}/probe/work")],
            watch_matching: vec![PublicationId(0)],
            ..Declarations::default()
        }
    }

    fn handle(&mut self, _now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        match input {
            Input::Matching { matching, .. } => {
                self.matching.push(matching);
                if matching {
                    out.set_answer(QueryableId(0), b"{\"standing\":true}");
                }
            }
            Input::Query { id, .. } => {
                self.queries.fetch_add(1, Ordering::Relaxed);
                out.reply(id, b"{\"standing\":false}");
            }
            Input::Wake => self.wakes += 1,
            _ => {}
        }
    }

    fn next_wake_ns(&self) -> Option<u64> {
        Some(self.wakes * PERIOD_NS)
    }

    fn finished(&self) -> bool {
        self.wakes >= self.finish_after
    }
}

fn ask(session: &zenoh::Session, key: &str) -> Option<String> {
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until {
        let replies = session
            .get(key)
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        if let Ok(reply) = replies.recv()
            && let Ok(sample) = reply.result()
        {
            return Some(sample.payload().try_to_string().unwrap().to_string());
        }
        // No queryable yet: zenoh answers at once with nothing.
        thread::sleep(Duration::from_millis(10));
    }
    None
}

#[test]
fn subscribers_are_reported_and_a_standing_answer_is_given_without_the_node() {
    let (hub, member, prefix) = sessions("matching");
    let stop = Arc::new(AtomicBool::new(false));
    let mut options = RunOptions::new(Pacing::Lockstep, Arc::clone(&stop));
    options.delivery = Delivery::Queued { depth: 16 };
    // The work queryable goes to the process: its handler answers, not the node.
    let delegated = Arc::new(std::sync::atomic::AtomicU64::new(0));
    {
        let delegated = Arc::clone(&delegated);
        let key = format!("{prefix}/probe/work");
        options.delegate = vec![(
            QueryableId(1),
            QueryHandler(Arc::new(move |query: zenoh::query::Query| {
                delegated.fetch_add(1, Ordering::Relaxed);
                let _ = query.reply(key.as_str(), "{\"delegated\":true}").wait();
            })),
        )];
    }
    let queries = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let runner = {
        let prefix = prefix.clone();
        let queries = Arc::clone(&queries);
        thread::spawn(move || {
            let probe = Probe {
                prefix,
                matching: Vec::new(),
                queries,
                wakes: 0,
                finish_after: u64::MAX,
            };
            run_node(&hub, probe, &options).unwrap()
        })
    };
    // Before anything subscribes, the node answers itself.
    assert_eq!(
        ask(&member, &format!("{prefix}/probe/info")).as_deref(),
        Some("{\"standing\":false}")
    );
    let subscriber = member
        .declare_subscriber(format!("{prefix}/probe/out"))
        .wait()
        .unwrap();
    // The node answers until it has heard of the subscriber; the driver from then on.
    let until = Instant::now() + Duration::from_secs(10);
    let mut answer = None;
    while Instant::now() < until {
        answer = ask(&member, &format!("{prefix}/probe/info"));
        if answer.as_deref() == Some("{\"standing\":true}") {
            break;
        }
        thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(answer.as_deref(), Some("{\"standing\":true}"));
    let node_answers = queries.load(Ordering::Relaxed);
    for _ in 0..3 {
        assert_eq!(
            ask(&member, &format!("{prefix}/probe/info")).as_deref(),
            Some("{\"standing\":true}")
        );
    }
    assert_eq!(
        queries.load(Ordering::Relaxed),
        node_answers,
        "the standing answer is given without the node"
    );
    assert_eq!(
        ask(&member, &format!("{prefix}/probe/work")).as_deref(),
        Some("{\"delegated\":true}")
    );
    drop(subscriber);
    let until = Instant::now() + Duration::from_secs(10);
    stop.store(true, Ordering::Relaxed);
    let (probe, report) = runner.join().unwrap();
    assert!(Instant::now() < until);
    assert_eq!(probe.matching.first(), Some(&false), "{:?}", probe.matching);
    assert!(probe.matching.contains(&true), "{:?}", probe.matching);
    assert!(node_answers >= 1);
    assert_eq!(report.counters.queries, node_answers);
    assert_eq!(report.counters.standing_answers, 4);
    assert_eq!(delegated.load(Ordering::Relaxed), 1);
}

#[test]
fn an_error_from_the_hook_ends_the_run_with_it() {
    let (hub, _member, prefix) = sessions("hook");
    let options = RunOptions::new(Pacing::RealTime, Arc::new(AtomicBool::new(false)));
    let probe = Probe {
        prefix,
        matching: Vec::new(),
        queries: Arc::default(),
        wakes: 0,
        finish_after: u64::MAX,
    };
    let started = Instant::now();
    let err = run_node_with(&hub, probe, &options, |probe: &mut Probe, _| {
        if probe.wakes >= 3 {
            return Err("the trace disk is full".into());
        }
        Ok(())
    })
    .err()
    .unwrap();
    assert!(started.elapsed() < Duration::from_secs(5));
    assert!(matches!(err, RunError::Hook(_)), "{err:?}");
    assert_eq!(err.to_string(), "the trace disk is full");
}

#[test]
fn answer_times_are_measured_and_a_spinning_wait_keeps_its_deadlines() {
    let (hub, member, prefix) = sessions("answer");
    let stop_echo = Arc::new(AtomicBool::new(false));
    let mut echo_options = RunOptions::new(Pacing::RealTime, Arc::clone(&stop_echo));
    echo_options.answer_time = Some((SubscriptionId(0), PublicationId(0)));
    let echo = {
        let prefix = prefix.clone();
        thread::spawn(move || run_node(&member, Echo { prefix, echoed: 0 }, &echo_options).unwrap())
    };
    let stop = Arc::new(AtomicBool::new(false));
    let mut options = RunOptions::new(Pacing::RealTime, Arc::clone(&stop));
    options.delivery = Delivery::Queued { depth: 64 };
    options.spin = Spin::Adaptive {
        max: Duration::from_micros(300),
    };
    let pinger = Pinger {
        prefix,
        sent: 0,
        answers: 0,
        limit: 30,
        echo_seen: false,
        next_ns: 0,
        round_trips_ns: Vec::new(),
        sent_at_ns: Vec::new(),
    };
    let watchdog = {
        let stop = Arc::clone(&stop);
        thread::spawn(move || {
            let until = Instant::now() + Duration::from_secs(20);
            while Instant::now() < until && !stop.load(Ordering::Relaxed) {
                thread::sleep(Duration::from_millis(20));
            }
            stop.store(true, Ordering::Relaxed);
        })
    };
    let (pinger, report) = run_node(&hub, pinger, &options).unwrap();
    stop.store(true, Ordering::Relaxed);
    stop_echo.store(true, Ordering::Relaxed);
    watchdog.join().unwrap();
    let (echo, echo_report) = echo.join().unwrap();
    assert_eq!(pinger.answers, 30, "{:?}", report.counters);
    let answer = echo_report.answer.expect("answer times were asked for");
    assert_eq!(answer.count(), echo.echoed, "one answer time per echo");
    assert!(answer.max_us().unwrap() < 1e6);
    assert!(report.answer.is_none());
}

/// Publishes nothing; its token waits for a subscriber on its one publication.
struct Announcer {
    prefix: String,
}

impl Node for Announcer {
    fn declarations(&self) -> Declarations {
        let p = &self.prefix;
        Declarations {
            publications: vec![Publication {
                key: format!("{p}/announcer/state"),
                traffic: Traffic::Telemetry,
                encoding: PayloadEncoding::Wire,
            }],
            token: Some(format!("{p}/alive/announcer")),
            announce_after: vec![PublicationId(0)],
            ..Declarations::default()
        }
    }

    fn handle(&mut self, _now_ns: u64, _input: Input<'_>, _out: &mut dyn Outbox) {}

    fn next_wake_ns(&self) -> Option<u64> {
        None
    }

    fn finished(&self) -> bool {
        false
    }
}

/// Whether the token on `key` is alive, as `session` sees it now.
fn token_seen(session: &zenoh::Session, key: &str) -> bool {
    let replies = session
        .liveliness()
        .get(key)
        .timeout(Duration::from_millis(300))
        .wait()
        .unwrap();
    std::iter::from_fn(|| replies.recv().ok()).any(|reply| reply.result().is_ok())
}

#[test]
fn the_token_waits_for_a_subscriber_on_the_publications_it_is_announced_after() {
    let (hub, member, prefix) = sessions("announce");
    let stop = Arc::new(AtomicBool::new(false));
    let options = RunOptions::new(Pacing::Lockstep, Arc::clone(&stop));
    let runner = {
        let prefix = prefix.clone();
        thread::spawn(move || run_node(&hub, Announcer { prefix }, &options).unwrap())
    };
    let token = format!("{prefix}/alive/announcer");
    // No subscriber: no token, for two seconds (and still the run goes on). The driver's
    // wait starts once its declarations are made, a little after this window does: the
    // window is long enough that the wait it counts still passes a second.
    let quiet_until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < quiet_until {
        assert!(
            !token_seen(&member, &token),
            "announced without a subscriber"
        );
    }
    let subscribed_at = Instant::now();
    let _subscriber = member
        .declare_subscriber(format!("{prefix}/announcer/state"))
        .wait()
        .unwrap();
    let until = Instant::now() + Duration::from_secs(10);
    while !token_seen(&member, &token) {
        assert!(Instant::now() < until, "never announced, with a subscriber");
    }
    eprintln!(
        "announced {:?} after the subscriber",
        subscribed_at.elapsed()
    );
    stop.store(true, Ordering::Relaxed);
    let (_, report) = runner.join().unwrap();
    assert!(report.counters.announce_wait_ms >= 1000, "{report:?}");
    assert_eq!(report.counters.announced_unmatched, 0);
    assert!(report.announce_notice().unwrap().contains("once its peers"));
}

#[test]
fn without_a_subscriber_the_token_goes_out_at_the_bound_and_says_so() {
    let (hub, member, prefix) = sessions("announce-bound");
    let stop = Arc::new(AtomicBool::new(false));
    let mut options = RunOptions::new(Pacing::Lockstep, Arc::clone(&stop));
    options.announce_within = Duration::from_millis(500);
    let runner = {
        let prefix = prefix.clone();
        thread::spawn(move || run_node(&hub, Announcer { prefix }, &options).unwrap())
    };
    let token = format!("{prefix}/alive/announcer");
    let until = Instant::now() + Duration::from_secs(10);
    while !token_seen(&member, &token) {
        assert!(Instant::now() < until, "never announced");
    }
    stop.store(true, Ordering::Relaxed);
    let (_, report) = runner.join().unwrap();
    assert_eq!(report.counters.announced_unmatched, 1, "{report:?}");
    assert!((500..5000).contains(&report.counters.announce_wait_ms));
    assert!(
        report
            .announce_notice()
            .unwrap()
            .contains("without the subscribers")
    );
}
