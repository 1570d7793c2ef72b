//! `ZenohArgs` -> `zenoh::Config`: defaults per role, flags, a config file, errors.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use clap::Parser;
use zenoh_driver::session::{
    DEFAULT_HUB_ENDPOINT, DEFAULT_LEASE_MS, DEFAULT_MEMBER_LISTEN, DEFAULT_REAL_TIME_QUEUE_BATCHES,
};
use zenoh_driver::{Role, SessionError, ZenohArgs};

/// A binary's parser with the shared flags flattened in, as every binary does it.
#[derive(Debug, Parser)]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// A flag of the binary itself, to check that the flattened ones do not clash.
    #[arg(long)]
    joint: Option<String>,
}

fn args(argv: &[&str]) -> ZenohArgs {
    let mut full = vec!["bin"];
    full.extend_from_slice(argv);
    Cli::try_parse_from(full).unwrap().zenoh
}

fn get(config: &zenoh::Config, key: &str) -> serde_json::Value {
    serde_json::from_str(&config.get_json(key).unwrap()).unwrap()
}

fn strings(value: serde_json::Value) -> Vec<String> {
    serde_json::from_value(value).unwrap()
}

#[test]
fn clap_definition_is_consistent() {
    use clap::CommandFactory;
    Cli::command().debug_assert();
}

#[test]
fn defaults_for_a_member() {
    let a = args(&[]);
    assert_eq!(a, ZenohArgs::default());
    let c = a.to_config(Role::Member).unwrap();
    assert_eq!(get(&c, "mode"), "peer");
    assert_eq!(
        strings(get(&c, "listen/endpoints")),
        [DEFAULT_MEMBER_LISTEN]
    );
    assert_eq!(
        strings(get(&c, "connect/endpoints")),
        [DEFAULT_HUB_ENDPOINT]
    );
    assert_eq!(get(&c, "scouting/multicast/enabled"), false);
    assert_eq!(get(&c, "transport/link/tx/lease"), DEFAULT_LEASE_MS);
    assert_eq!(
        get(&c, "transport/link/tx/queue/size/real_time"),
        DEFAULT_REAL_TIME_QUEUE_BATCHES
    );
    assert_eq!(a.keys().unwrap().prefix(), "rehabexos");
}

#[test]
fn a_tool_is_a_client_of_the_hub_unless_it_listens_or_asks_for_peer_mode() {
    let c = args(&[]).to_config(Role::Tool).unwrap();
    assert_eq!(get(&c, "mode"), "client");
    assert!(strings(get(&c, "listen/endpoints")).is_empty());
    assert_eq!(
        strings(get(&c, "connect/endpoints")),
        [DEFAULT_HUB_ENDPOINT]
    );
    let c = args(&["-e", "tcp/10.0.0.1:7448", "--insecure"])
        .to_config(Role::Tool)
        .unwrap();
    assert_eq!(get(&c, "mode"), "client");
    assert_eq!(strings(get(&c, "connect/endpoints")), ["tcp/10.0.0.1:7448"]);
    // Listening only makes sense as a peer member of the mesh.
    let c = args(&["-l", "tcp/10.0.0.2:0", "--insecure"])
        .to_config(Role::Tool)
        .unwrap();
    assert_eq!(get(&c, "mode"), "peer");
    assert_eq!(strings(get(&c, "listen/endpoints")), ["tcp/10.0.0.2:0"]);
    let c = args(&["--mode", "peer"]).to_config(Role::Tool).unwrap();
    assert_eq!(get(&c, "mode"), "peer");
    assert_eq!(
        strings(get(&c, "listen/endpoints")),
        [DEFAULT_MEMBER_LISTEN]
    );
}

#[test]
fn defaults_for_the_hub() {
    let c = args(&[]).to_config(Role::Hub).unwrap();
    assert_eq!(get(&c, "mode"), "peer");
    assert_eq!(strings(get(&c, "listen/endpoints")), [DEFAULT_HUB_ENDPOINT]);
    assert!(strings(get(&c, "connect/endpoints")).is_empty());
    assert_eq!(DEFAULT_HUB_ENDPOINT, "tcp/127.0.0.1:7448");
}

#[test]
fn flags_replace_defaults() {
    let a = args(&[
        "-l",
        "tcp/127.0.0.1:17000",
        "--listen",
        "tcp/127.0.0.1:17001",
        "-e",
        "tcp/127.0.0.1:18000",
        "--connect",
        "tcp/10.0.0.2:7447",
        "--mode",
        "router",
        "--multicast-scouting",
        "--zenoh-lease-ms",
        "750",
        "--prefix",
        "lab/rx",
        "--joint",
        "J1",
        "--insecure",
    ]);
    let c = a.to_config(Role::Member).unwrap();
    assert_eq!(get(&c, "mode"), "router");
    assert_eq!(
        strings(get(&c, "listen/endpoints")),
        ["tcp/127.0.0.1:17000", "tcp/127.0.0.1:17001"]
    );
    assert_eq!(
        strings(get(&c, "connect/endpoints")),
        ["tcp/127.0.0.1:18000", "tcp/10.0.0.2:7447"]
    );
    assert_eq!(get(&c, "scouting/multicast/enabled"), true);
    assert_eq!(get(&c, "transport/link/tx/lease"), 750);
    assert_eq!(
        a.keys().unwrap().sensor(protocol::JointId::new(1).unwrap()),
        "lab/rx/J1/sensor"
    );
}

#[test]
fn client_mode_does_not_listen() {
    let c = args(&["--mode", "client"]).to_config(Role::Hub).unwrap();
    assert_eq!(get(&c, "mode"), "client");
    assert!(strings(get(&c, "listen/endpoints")).is_empty());
    assert_eq!(
        strings(get(&c, "connect/endpoints")),
        [DEFAULT_HUB_ENDPOINT]
    );
}

#[test]
fn a_config_file_is_authoritative_except_for_flags() {
    let dir = std::env::temp_dir().join(format!("protocol-session-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("zenoh.json5");
    std::fs::write(
        &path,
        r#"{
            // a comment, as JSON5 allows
            mode: "client",
            connect: { endpoints: ["tcp/127.0.0.1:19000"] },
            transport: { link: { tx: { lease: 4000 } } },
        }"#,
    )
    .unwrap();
    let file = path.to_str().unwrap();

    let c = args(&["-c", file]).to_config(Role::Member).unwrap();
    assert_eq!(get(&c, "mode"), "client");
    assert_eq!(
        strings(get(&c, "connect/endpoints")),
        ["tcp/127.0.0.1:19000"]
    );
    assert_eq!(get(&c, "transport/link/tx/lease"), 4000);
    // Our queue default is not forced onto a file.
    assert_eq!(get(&c, "transport/link/tx/queue/size/real_time"), 2);

    // A peer with this file listens on zenoh's own default, every address
    // (`tcp/[::]:0`): refused off loopback without TLS, unless --insecure.
    let exposed = args(&["--zenoh-config", file, "--mode", "peer"])
        .to_config(Role::Member)
        .unwrap_err();
    assert!(
        exposed.to_string().contains("tcp/[::]:0 leaves loopback"),
        "{exposed}"
    );
    let c = args(&[
        "--zenoh-config",
        file,
        "--mode",
        "peer",
        "-e",
        "tcp/127.0.0.1:19001",
        "--insecure",
    ])
    .to_config(Role::Member)
    .unwrap();
    assert_eq!(get(&c, "mode"), "peer");
    assert_eq!(
        strings(get(&c, "connect/endpoints")),
        ["tcp/127.0.0.1:19001"]
    );

    std::fs::write(&path, "{ mode: ").unwrap();
    let err = args(&["-c", file]).to_config(Role::Member).unwrap_err();
    assert!(matches!(err, SessionError::ConfigFile { .. }), "{err}");
    assert!(err.to_string().contains("zenoh.json5"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();

    let err = args(&["-c", "/nonexistent/zenoh.json5"])
        .to_config(Role::Member)
        .unwrap_err();
    assert!(
        err.to_string().contains("/nonexistent/zenoh.json5"),
        "{err}"
    );
}

#[test]
fn bad_flags_are_named() {
    let err = args(&["-l", "nonsense"]).to_config(Role::Hub).unwrap_err();
    assert!(
        matches!(
            err,
            SessionError::BadEndpoint {
                flag: "--listen",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("nonsense"), "{err}");
    let err = args(&["-e", "tcp"]).to_config(Role::Member).unwrap_err();
    assert!(
        matches!(
            err,
            SessionError::BadEndpoint {
                flag: "--connect",
                ..
            }
        ),
        "{err}"
    );
    let err = args(&["--zenoh-lease-ms", "0"])
        .to_config(Role::Member)
        .unwrap_err();
    assert!(matches!(err, SessionError::BadLease(0)), "{err}");
    assert!(args(&["--prefix", "a/*"]).keys().is_err());
    let bad_mode = Cli::try_parse_from(["bin", "--mode", "hub"]);
    assert!(bad_mode.is_err());
}

#[test]
fn members_retry_the_hub_quickly() {
    let c = args(&[]).to_config(Role::Member).unwrap();
    let retry = get(&c, "connect/retry");
    assert_eq!(retry["period_init_ms"], 100, "{retry}");
    assert_eq!(retry["period_max_ms"], 1000, "{retry}");
}

#[test]
fn free_loopback_port_is_bindable_and_below_the_ephemeral_range() {
    let low = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    for _ in 0..20 {
        let port = zenoh_driver::free_loopback_port().unwrap();
        assert!((10_000..low).contains(&port), "{port}");
        assert!(std::net::TcpListener::bind(("127.0.0.1", port)).is_ok());
    }
}

/// A deployment asks for a port per process before any binds: they must all differ. The
/// draws are random, so 2000 of them in a range of about 22 000 would repeat one almost
/// surely if repeats were allowed (none repeating has a chance of about e^-88).
#[test]
fn free_loopback_port_never_hands_out_a_port_twice() {
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..2000 {
        let port = zenoh_driver::free_loopback_port().unwrap();
        assert!(seen.insert(port), "port {port} handed out twice");
    }
}

#[test]
fn lowlatency_turns_qos_off_and_stamp_transit_is_parsed() {
    let plain = args(&[]).to_config(Role::Member).unwrap();
    assert_eq!(get(&plain, "transport/unicast/lowlatency"), false);
    assert_eq!(get(&plain, "transport/unicast/qos/enabled"), true);
    let a = args(&["--zenoh-lowlatency", "--stamp-transit"]);
    assert!(a.lowlatency && a.stamp_transit);
    let c = a.to_config(Role::Hub).unwrap();
    assert_eq!(get(&c, "transport/unicast/lowlatency"), true);
    // zenoh refuses lowlatency with QoS on.
    assert_eq!(get(&c, "transport/unicast/qos/enabled"), false);
    // A session opens with it.
    let mut a = a;
    a.listen = vec![format!(
        "tcp/127.0.0.1:{}",
        zenoh_driver::free_loopback_port().unwrap()
    )];
    let session = a.open(Role::Hub).unwrap();
    drop(session);
}
