//! One TLS link carrying traffic both ways at once, as every secured real-time link does
//! (the plant's sensor samples one way, the agents' commands the other). Two peer
//! sessions with mutually authenticated TLS (certificates from the shipped
//! `gen-certs.sh`) publish numbered messages of varied sizes to each other at full
//! speed for a few seconds, reliably and blocking on congestion, so nothing may be
//! dropped: each side must receive every message of the other, in order.
//!
//! The published zenoh-link-tls 1.10.2 lets a link's reader and writer use the one
//! rustls connection at the same time; a write that meets a read in progress fails
//! (`handshake not complete`), the link closes and the messages in flight are lost, or
//! memory is corrupted. The workspace builds a patched copy (vendor/zenoh-link-tls).
//!
//! Needs `openssl` (the certificates) like any deployment.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// How long both sides publish.
const PUBLISH_FOR: Duration = Duration::from_secs(4);
/// How long the last messages may take to arrive after the publishers stop.
const DRAIN_FOR: Duration = Duration::from_secs(10);

/// A peer session on TLS only, with mutual authentication, listening or connecting on
/// `endpoint`; no scouting, so the two sessions meet only over that one link.
fn tls_session(certs: &Path, name: &str, listen: bool, endpoint: &str) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    let file = |f: &str| format!("{:?}", certs.join(f).display().to_string());
    let endpoints = format!("[{endpoint:?}]");
    let settings = [
        ("mode", r#""peer""#.to_owned()),
        ("scouting/multicast/enabled", "false".to_owned()),
        ("scouting/gossip/enabled", "false".to_owned()),
        (
            "listen/endpoints",
            if listen {
                endpoints.clone()
            } else {
                "[]".to_owned()
            },
        ),
        (
            "connect/endpoints",
            if listen { "[]".to_owned() } else { endpoints },
        ),
        ("transport/link/protocols", r#"["tls"]"#.to_owned()),
        ("transport/link/tls/root_ca_certificate", file("ca.pem")),
        ("transport/link/tls/enable_mtls", "true".to_owned()),
        (
            "transport/link/tls/listen_certificate",
            file(&format!("{name}.pem")),
        ),
        (
            "transport/link/tls/listen_private_key",
            file(&format!("{name}.key")),
        ),
        (
            "transport/link/tls/connect_certificate",
            file(&format!("{name}.pem")),
        ),
        (
            "transport/link/tls/connect_private_key",
            file(&format!("{name}.key")),
        ),
    ];
    for (key, value) in settings {
        config
            .insert_json5(key, &value)
            .unwrap_or_else(|e| panic!("{key} = {value}: {e}"));
    }
    zenoh::open(config).wait().unwrap()
}

/// What one side received: how many messages, and the first that was out of order.
#[derive(Default)]
struct Received {
    count: AtomicU64,
    /// `(expected, got)` of the first message out of order.
    first_gap: Mutex<Option<(u64, u64)>>,
}

fn subscribe(session: &zenoh::Session, key: &'static str) -> (Arc<Received>, impl Sized) {
    let received = Arc::new(Received::default());
    let counter = received.clone();
    let subscriber = session
        .declare_subscriber(key)
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let got = u64::from_le_bytes(bytes[..8].try_into().unwrap());
            let expected = counter.count.fetch_add(1, Ordering::SeqCst);
            if got != expected {
                counter
                    .first_gap
                    .lock()
                    .unwrap()
                    .get_or_insert((expected, got));
            }
        })
        .wait()
        .unwrap();
    (received, subscriber)
}

/// Publishes numbered messages on `key` until `until`; returns how many it sent. The
/// sizes cycle from 16 B to 48 KiB, so the link sees small and multi-record batches.
// Publications are reliable by default.
fn publish_until(session: zenoh::Session, key: &'static str, until: Instant) -> u64 {
    let publisher = session
        .declare_publisher(key)
        .congestion_control(CongestionControl::Block)
        .wait()
        .unwrap();
    let sizes = [16usize, 200, 1_500, 9_000, 49_152];
    let mut payload = vec![0xa5u8; 49_152];
    let mut sent = 0u64;
    while Instant::now() < until {
        let size = sizes[(sent % sizes.len() as u64) as usize];
        payload[..8].copy_from_slice(&sent.to_le_bytes());
        publisher.put(&payload[..size]).wait().unwrap();
        sent += 1;
    }
    sent
}

#[test]
fn a_tls_link_carries_traffic_both_ways_at_once_without_losing_a_message() {
    let dir = std::env::temp_dir().join(format!("rehabexos-tls-link-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    rehabexos_tests::procs::gen_certs(&dir, &[("NAMES", "left right")])
        .unwrap_or_else(|e| panic!("{e}"));
    let port = zenoh_driver::free_loopback_port().unwrap();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let left = tls_session(&dir, "left", true, &endpoint);
    let right = tls_session(&dir, "right", false, &endpoint);

    let give_up = Instant::now() + Duration::from_secs(20);
    while left.info().peers_zid().wait().next().is_none() {
        assert!(
            Instant::now() < give_up,
            "the two sessions never connected over {endpoint}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let (at_left, _left_sub) = subscribe(&left, "tls-link-test/to-left");
    let (at_right, _right_sub) = subscribe(&right, "tls-link-test/to-right");
    // Declarations travel over the link too; let them arrive before publishing.
    std::thread::sleep(Duration::from_millis(500));

    let until = Instant::now() + PUBLISH_FOR;
    let (l, r) = (left.clone(), right.clone());
    let to_right = std::thread::spawn(move || publish_until(l, "tls-link-test/to-right", until));
    let to_left = std::thread::spawn(move || publish_until(r, "tls-link-test/to-left", until));
    let sent_to_right = to_right.join().unwrap();
    let sent_to_left = to_left.join().unwrap();

    let give_up = Instant::now() + DRAIN_FOR;
    while (at_right.count.load(Ordering::SeqCst) < sent_to_right
        || at_left.count.load(Ordering::SeqCst) < sent_to_left)
        && Instant::now() < give_up
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::fs::remove_dir_all(&dir).ok();
    for (side, received, sent) in [
        ("right", &at_right, sent_to_right),
        ("left", &at_left, sent_to_left),
    ] {
        if let Some((expected, got)) = *received.first_gap.lock().unwrap() {
            panic!("{side} got message {got} where {expected} was due: the link lost messages");
        }
        assert_eq!(
            received.count.load(Ordering::SeqCst),
            sent,
            "{side} received fewer messages than were sent to it"
        );
        assert!(
            sent > 1_000,
            "only {sent} messages sent to {side} in {PUBLISH_FOR:?}"
        );
    }
    eprintln!(
        "sent {sent_to_right} to the right and {sent_to_left} to the left; all arrived, in order"
    );
}
