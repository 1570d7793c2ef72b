//! The shipped security configuration (`config/security/*.json5`, docs/security.md):
//! every role file loads as a zenoh configuration, carries the same access-control
//! policy and the same transport settings as the built-in defaults, and that policy
//! grants exactly the keys of `protocol/src/keys.rs` to exactly the roles that
//! produce them, so the ACL cannot silently drift from the code. Also the session
//! builder's checks of a security configuration (missing or broken certificate files,
//! combinations that cannot work), each error naming the file and the field.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use protocol::JointId;
use protocol::keys::{JointKeys, JointLeaf, Keys};
use serde_json::{Value, json};
use zenoh_driver::session::{
    CONNECT_RETRY_INIT_MS, CONNECT_RETRY_MAX_MS, DEFAULT_LEASE_MS, DEFAULT_REAL_TIME_QUEUE_BATCHES,
};
use zenoh_driver::{Role, SessionError, ZenohArgs};

const ROLES: [&str; 4] = ["supervisor", "agent", "plant", "monitor"];

fn security_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security")
}

fn load(role: &str) -> zenoh::Config {
    let path = security_dir().join(format!("{role}.json5"));
    zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn get(config: &zenoh::Config, key: &str) -> Value {
    serde_json::from_str(&config.get_json(key).unwrap()).unwrap()
}

fn joints() -> Vec<JointId> {
    ["J1", "J2", "J3", "J4"]
        .iter()
        .map(|j| j.parse().unwrap())
        .collect()
}

/// (subject CN, flow, message, key expression) for every allow of the policy.
type Grant = (String, String, String, String);

fn grants(acl: &Value) -> BTreeSet<Grant> {
    let rules: BTreeMap<&str, &Value> = acl["rules"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["id"].as_str().unwrap(), r))
        .collect();
    let subjects: BTreeMap<&str, Vec<String>> = acl["subjects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let names = s["cert_common_names"]
                .as_array()
                .unwrap()
                .iter()
                .map(|n| n.as_str().unwrap().to_owned())
                .collect();
            (s["id"].as_str().unwrap(), names)
        })
        .collect();
    let mut out = BTreeSet::new();
    for policy in acl["policies"].as_array().unwrap() {
        for rule_id in policy["rules"].as_array().unwrap() {
            let rule = rules[rule_id.as_str().unwrap()];
            assert_eq!(rule["permission"], "allow", "{rule}");
            for subject_id in policy["subjects"].as_array().unwrap() {
                for cn in &subjects[subject_id.as_str().unwrap()] {
                    for flow in rule["flows"].as_array().unwrap() {
                        for message in rule["messages"].as_array().unwrap() {
                            for key in rule["key_exprs"].as_array().unwrap() {
                                out.insert((
                                    cn.clone(),
                                    flow.as_str().unwrap().to_owned(),
                                    message.as_str().unwrap().to_owned(),
                                    key.as_str().unwrap().to_owned(),
                                ));
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// What each identity may do, derived from [`Keys`] (the keys the binaries use).
fn expected_grants() -> BTreeSet<Grant> {
    let keys = Keys::default();
    let mut out = BTreeSet::new();
    let mut allow = |cn: &str, flow: &str, messages: &[&str], keys: &[String]| {
        for m in messages {
            for k in keys {
                out.insert((cn.to_owned(), flow.to_owned(), (*m).to_owned(), k.clone()));
            }
        }
    };
    let agents: Vec<(String, JointKeys)> = joints()
        .into_iter()
        .map(|j| (format!("agent-{j}"), keys.joint(j)))
        .collect();
    let mut everyone = vec![String::from("supervisor"), String::from("plant")];
    everyone.extend(agents.iter().map(|(cn, _)| cn.clone()));
    everyone.push(String::from("monitor"));

    for cn in &everyone {
        allow(
            cn,
            "ingress",
            &[
                "declare_subscriber",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            &[keys.everything()],
        );
        allow(
            cn,
            "ingress",
            &["query"],
            &[keys.every_joint(JointLeaf::Info)],
        );
        allow(
            cn,
            "egress",
            &[
                "put",
                "delete",
                "declare_subscriber",
                "query",
                "declare_queryable",
                "reply",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            &[keys.everything()],
        );
    }

    let mut supervisor_puts: Vec<String> = agents.iter().map(|(_, k)| k.setpoint.clone()).collect();
    supervisor_puts.extend([
        keys.supervisor_command(),
        keys.supervisor_tick(),
        keys.supervisor_status(),
    ]);
    allow("supervisor", "ingress", &["put"], &supervisor_puts);
    allow(
        "supervisor",
        "ingress",
        &["declare_queryable", "reply"],
        &[keys.supervisor_operator(), keys.supervisor_info()],
    );
    allow(
        "supervisor",
        "ingress",
        &["liveliness_token"],
        &[keys.alive_supervisor()],
    );
    let mut operate = vec![keys.supervisor_operator()];
    operate.extend(agents.iter().map(|(_, k)| k.tune.clone()));
    operate.extend(agents.iter().map(|(_, k)| k.blackbox.clone()));
    allow("supervisor", "ingress", &["query"], &operate);

    let mut plant_puts = Vec::new();
    for (cn, k) in &agents {
        // Destructured in full: a new per-joint key fails to compile here until the
        // policy says who may produce it.
        let JointKeys {
            joint: _,
            sensor,
            interaction,
            command,
            setpoint: _,
            state,
            status,
            info,
            tune,
            blackbox,
            truth,
            alive,
        } = k;
        allow(
            cn,
            "ingress",
            &["put"],
            &[command.clone(), state.clone(), status.clone()],
        );
        allow(
            cn,
            "ingress",
            &["declare_queryable", "reply"],
            &[info.clone(), tune.clone(), blackbox.clone()],
        );
        allow(
            cn,
            "ingress",
            &["liveliness_token"],
            std::slice::from_ref(alive),
        );
        // The handle force sensors are the plant's in the simulation (a rig's own
        // sensor node would get its own identity).
        plant_puts.extend([sensor.clone(), interaction.clone(), truth.clone()]);
    }
    plant_puts.push(keys.plant_status());
    allow("plant", "ingress", &["put"], &plant_puts);
    allow(
        "plant",
        "ingress",
        &["declare_queryable", "reply"],
        &[keys.plant_info()],
    );
    allow(
        "plant",
        "ingress",
        &["liveliness_token"],
        &[keys.alive_plant()],
    );
    out
}

#[test]
fn every_role_file_loads_and_carries_the_same_policy() {
    let policies: Vec<Value> = ROLES
        .iter()
        .map(|role| get(&load(role), "access_control"))
        .collect();
    for (role, policy) in ROLES.iter().zip(&policies) {
        assert_eq!(policy, &policies[0], "{role}.json5 has another policy");
        assert_eq!(policy["enabled"], true, "{role}");
        assert_eq!(policy["default_permission"], "deny", "{role}");
    }
}

#[test]
fn the_policy_grants_exactly_the_keys_the_code_uses() {
    let acl = get(&load("supervisor"), "access_control");
    let actual = grants(&acl);
    let expected = expected_grants();
    let missing: Vec<_> = expected.difference(&actual).collect();
    let extra: Vec<_> = actual.difference(&expected).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "the shipped ACL differs from the keys of protocol::keys\nmissing: {missing:#?}\nextra: {extra:#?}"
    );
}

/// The key table at the top of `protocol/src/keys.rs`, expanded for the four joints and
/// the three processes with tokens: every key the documentation lists.
fn documented_keys() -> BTreeSet<String> {
    let source = include_str!("../../protocol/src/keys.rs");
    let mut out = BTreeSet::new();
    for line in source.lines() {
        let Some(rest) = line.strip_prefix("//! <prefix>/") else {
            continue;
        };
        let pattern = rest.split_whitespace().next().unwrap();
        let mut expanded = vec![format!("rehabexos/{pattern}")];
        for (placeholder, values) in [
            ("<joint>", vec!["J1", "J2", "J3", "J4"]),
            (
                "<process>",
                vec!["J1", "J2", "J3", "J4", "plant", "supervisor"],
            ),
        ] {
            expanded = expanded
                .into_iter()
                .flat_map(|k| {
                    if k.contains(placeholder) {
                        values.iter().map(|v| k.replace(placeholder, v)).collect()
                    } else {
                        vec![k]
                    }
                })
                .collect();
        }
        out.extend(expanded);
    }
    out
}

#[test]
fn every_documented_key_has_exactly_one_producer_and_the_acl_names_no_other_key() {
    let documented = documented_keys();
    assert!(documented.len() >= 40, "{documented:?}");
    let acl = get(&load("monitor"), "access_control");
    let grants = grants(&acl);
    let producing = ["put", "declare_queryable", "liveliness_token"];
    for key in &documented {
        let producers: BTreeSet<&String> = grants
            .iter()
            .filter(|(_, flow, m, k)| {
                flow == "ingress" && producing.contains(&m.as_str()) && k == key
            })
            .map(|(cn, ..)| cn)
            .collect();
        assert_eq!(producers.len(), 1, "{key}: produced by {producers:?}");
        assert!(!producers.contains(&String::from("monitor")), "{key}");
    }
    let keys = Keys::default();
    let wildcards = [keys.everything(), keys.every_joint(JointLeaf::Info)];
    for (_, _, _, key) in &grants {
        assert!(
            documented.contains(key) || wildcards.contains(key),
            "the ACL names {key}, which protocol/src/keys.rs does not document"
        );
    }
}

#[test]
fn role_files_use_the_built_in_transport_defaults_and_tls_only() {
    for role in ROLES {
        let c = load(role);
        assert_eq!(get(&c, "mode"), "peer", "{role}");
        assert_eq!(get(&c, "scouting/multicast/enabled"), false, "{role}");
        assert_eq!(
            get(&c, "transport/link/tx/lease"),
            DEFAULT_LEASE_MS,
            "{role}"
        );
        assert_eq!(
            get(&c, "transport/link/tx/queue/size/real_time"),
            DEFAULT_REAL_TIME_QUEUE_BATCHES,
            "{role}"
        );
        let retry = get(&c, "connect/retry");
        assert_eq!(retry["period_init_ms"], CONNECT_RETRY_INIT_MS, "{role}");
        assert_eq!(retry["period_max_ms"], CONNECT_RETRY_MAX_MS, "{role}");
        assert_eq!(get(&c, "transport/link/tls/enable_mtls"), true, "{role}");
        assert_eq!(
            get(&c, "transport/link/tls/verify_name_on_connect"),
            true,
            "{role}"
        );
        for key in ["listen/endpoints", "connect/endpoints"] {
            for endpoint in get(&c, key).as_array().unwrap() {
                assert!(
                    endpoint.as_str().unwrap().starts_with("tls/"),
                    "{role}: {key} {endpoint}"
                );
            }
        }
    }
}

/// A copy of a shipped role file in a temporary directory, with fake (but PEM-looking)
/// certificate files beside it, for the session builder's checks (no TLS handshake).
struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    fn new(name: &str) -> Scratch {
        let dir =
            std::env::temp_dir().join(format!("rehabexos-seccfg-{name}-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("certs")).unwrap();
        for role in ROLES {
            std::fs::copy(
                security_dir().join(format!("{role}.json5")),
                dir.join(format!("{role}.json5")),
            )
            .unwrap();
        }
        let mut files = vec![String::from("ca.pem")];
        for name in ["supervisor", "agent-J1", "plant", "monitor", "other"] {
            files.extend([format!("{name}.pem"), format!("{name}.key")]);
        }
        for file in files {
            std::fs::write(
                dir.join("certs").join(&file),
                "-----BEGIN TEST ONLY-----\n-----END TEST ONLY-----\n",
            )
            .unwrap();
        }
        Scratch { dir }
    }

    fn args(&self, role: &str) -> ZenohArgs {
        ZenohArgs {
            zenoh_config: Some(self.dir.join(format!("{role}.json5"))),
            ..ZenohArgs::default()
        }
    }

    fn edit(&self, role: &str, from: &str, to: &str) {
        let path = self.dir.join(format!("{role}.json5"));
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(from), "{from}");
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

#[test]
fn relative_certificate_paths_are_taken_from_the_config_files_directory() {
    let s = Scratch::new("relative");
    let c = s.args("supervisor").to_config(Role::Member).unwrap();
    assert_eq!(
        get(&c, "transport/link/tls/root_ca_certificate"),
        json!(s.dir.join("certs/ca.pem").to_string_lossy())
    );
    assert_eq!(
        get(&c, "transport/link/tls/connect_private_key"),
        json!(s.dir.join("certs/supervisor.key").to_string_lossy())
    );
    // Flags still override the file's endpoints.
    let mut a = s.args("supervisor");
    a.connect = vec![String::from("tls/10.0.0.1:7448")];
    let c = a.to_config(Role::Member).unwrap();
    assert_eq!(get(&c, "connect/endpoints"), json!(["tls/10.0.0.1:7448"]));
    assert_eq!(get(&c, "listen/endpoints"), json!(["tls/127.0.0.1:0"]));
}

#[test]
fn tls_cert_and_key_flags_replace_the_identity_for_listening_and_connecting() {
    let s = Scratch::new("flags");
    let mut a = s.args("supervisor");
    a.tls_cert = Some(s.dir.join("certs/other.pem"));
    a.tls_key = Some(s.dir.join("certs/other.key"));
    let c = a.to_config(Role::Member).unwrap();
    for field in ["listen_certificate", "connect_certificate"] {
        assert_eq!(
            get(&c, &format!("transport/link/tls/{field}")),
            json!(s.dir.join("certs/other.pem").to_string_lossy()),
            "{field}"
        );
    }
    for field in ["listen_private_key", "connect_private_key"] {
        assert_eq!(
            get(&c, &format!("transport/link/tls/{field}")),
            json!(s.dir.join("certs/other.key").to_string_lossy()),
            "{field}"
        );
    }
    // A missing file named by a flag is reported against the flag.
    a.tls_key = Some(s.dir.join("certs/nope.key"));
    let err = a.to_config(Role::Member).unwrap_err();
    let text = err.to_string();
    assert!(
        matches!(err, SessionError::TlsFile { .. })
            && text.contains("--tls-key")
            && text.contains("nope.key"),
        "{text}"
    );
}

#[test]
fn a_missing_certificate_file_is_named_with_its_field_and_config_file() {
    let s = Scratch::new("missing");
    std::fs::remove_file(s.dir.join("certs/supervisor.key")).unwrap();
    let err = s.args("supervisor").to_config(Role::Member).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, SessionError::TlsFile { .. }), "{text}");
    assert!(text.contains("supervisor.json5"), "{text}");
    assert!(
        text.contains("transport/link/tls/listen_private_key"),
        "{text}"
    );
    assert!(text.contains("certs/supervisor.key"), "{text}");
}

#[test]
fn a_file_that_is_not_pem_is_refused() {
    let s = Scratch::new("notpem");
    std::fs::write(s.dir.join("certs/ca.pem"), "not a certificate").unwrap();
    let text = s
        .args("supervisor")
        .to_config(Role::Member)
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("root_ca_certificate") && text.contains("not a PEM file"),
        "{text}"
    );
}

#[test]
fn combinations_that_cannot_work_are_refused_with_the_field_to_fix() {
    let s = Scratch::new("combos");
    s.edit("supervisor", "enable_mtls: true", "enable_mtls: false");
    let text = s
        .args("supervisor")
        .to_config(Role::Member)
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("cert_common_names") && text.contains("enable_mtls"),
        "{text}"
    );

    s.edit("agent", r#"listen_certificate: "certs/agent-J1.pem","#, "");
    let text = s
        .args("agent")
        .to_config(Role::Member)
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("agent.json5")
            && text.contains("listens on tls/127.0.0.1:0")
            && text.contains("transport/link/tls/listen_certificate"),
        "{text}"
    );
}

#[test]
fn a_broken_policy_fails_to_load_naming_the_file() {
    let s = Scratch::new("broken");
    s.edit(
        "monitor",
        r#"default_permission: "deny""#,
        r#"default_permission: "maybe""#,
    );
    let err = s.args("monitor").to_config(Role::Member).unwrap_err();
    let text = err.to_string();
    assert!(
        matches!(err, SessionError::ConfigFile { .. }) && text.contains("monitor.json5"),
        "{text}"
    );
}

#[test]
fn endpoints_on_loopback_and_unix_sockets_are_local_and_every_other_one_is_not() {
    use zenoh_driver::session::is_local_endpoint;
    for local in [
        "tcp/127.0.0.1:7448",
        "tcp/127.3.2.1:0",
        "tls/localhost:7448",
        "tcp/[::1]:7448",
        "udp/127.0.0.1:7448#iface=lo",
        "unixsock-stream//tmp/rehabexos.sock",
    ] {
        assert!(is_local_endpoint(local), "{local}");
    }
    for off in [
        "tcp/10.213.0.1:7448",
        "tcp/0.0.0.0:7448",
        "tcp/[::]:7448",
        "tls/plant.local:7448",
        "tcp/192.168.1.2:0",
        "garbage",
    ] {
        assert!(!is_local_endpoint(off), "{off}");
    }
}

#[test]
fn plain_tcp_off_loopback_is_refused_naming_what_is_missing_unless_insecure() {
    use zenoh_driver::LinkSecurity;
    let plain = ZenohArgs {
        listen: vec![String::from("tcp/10.213.0.1:7448")],
        ..ZenohArgs::default()
    };
    let err = plain.to_config(Role::Hub).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, SessionError::Exposed { .. }), "{text}");
    for what in [
        "tcp/10.213.0.1:7448 leaves loopback",
        "tcp/10.213.0.1:7448 is not TLS",
        "enable_mtls",
        "access control",
        "--insecure",
    ] {
        assert!(text.contains(what), "{what}: {text}");
    }
    let insecure = ZenohArgs {
        insecure: true,
        ..plain.clone()
    };
    assert_eq!(
        insecure.link_security(Role::Hub).unwrap(),
        LinkSecurity::Insecure
    );
    // A member connecting to such a hub, and multicast scouting, leave loopback too.
    let member = ZenohArgs {
        connect: vec![String::from("tcp/10.213.0.1:7448")],
        ..ZenohArgs::default()
    };
    assert!(member.to_config(Role::Member).is_err());
    let scouting = ZenohArgs {
        multicast_scouting: true,
        ..ZenohArgs::default()
    };
    let text = scouting.to_config(Role::Member).unwrap_err().to_string();
    assert!(text.contains("multicast scouting"), "{text}");
    // The defaults stay on loopback.
    assert_eq!(
        ZenohArgs::default().link_security(Role::Hub).unwrap(),
        LinkSecurity::Loopback
    );
    assert_eq!(
        ZenohArgs::default().link_security(Role::Tool).unwrap(),
        LinkSecurity::Loopback
    );
}

#[test]
fn the_role_files_off_loopback_are_secured_and_a_weakened_one_is_refused() {
    use zenoh_driver::LinkSecurity;
    let s = Scratch::new("exposure");
    let mut a = s.args("supervisor");
    a.listen = vec![String::from("tls/10.213.0.2:7449")];
    a.connect = vec![String::from("tls/10.213.0.1:7448")];
    assert_eq!(
        a.link_security(Role::Member).unwrap(),
        LinkSecurity::Secured
    );
    // --tls-ca replaces the file's CA.
    a.tls_ca = Some(s.dir.join("certs/other.pem"));
    let c = a.to_config(Role::Member).unwrap();
    assert_eq!(
        get(&c, "transport/link/tls/root_ca_certificate"),
        json!(s.dir.join("certs/other.pem").to_string_lossy())
    );
    // A plain endpoint beside the TLS ones is named.
    let mut mixed = a.clone();
    mixed.listen.push(String::from("tcp/10.213.0.2:7450"));
    let text = mixed.to_config(Role::Member).unwrap_err().to_string();
    assert!(text.contains("tcp/10.213.0.2:7450 is not TLS"), "{text}");
    // Without the ACL.
    s.edit("supervisor", "enabled: true,", "enabled: false,");
    let text = a.to_config(Role::Member).unwrap_err().to_string();
    assert!(
        text.contains("no deny-by-default access control") && !text.contains("is not TLS"),
        "{text}"
    );
}
