//! The key layout, checked with zenoh's own key-expression matching.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use protocol::keys::{JointLeaf, PLANT_PROCESS};
use protocol::{JointId, KeyError, Keys};
use zenoh::key_expr::KeyExpr;

fn j(n: u8) -> JointId {
    JointId::new(n).unwrap()
}

fn ke(s: &str) -> KeyExpr<'static> {
    KeyExpr::try_from(s.to_owned()).unwrap_or_else(|e| panic!("{s:?}: {e}"))
}

fn all_concrete_keys(keys: &Keys) -> Vec<String> {
    let mut all = Vec::new();
    for joint in [j(1), j(2), j(3), j(4), j(32)] {
        let jk = keys.joint(joint);
        all.extend([
            jk.sensor,
            jk.command,
            jk.setpoint,
            jk.state,
            jk.status,
            jk.info,
            jk.tune,
            jk.truth,
            jk.alive,
        ]);
    }
    all.extend([
        keys.plant_status(),
        keys.plant_info(),
        keys.supervisor_command(),
        keys.supervisor_status(),
        keys.supervisor_info(),
        keys.alive_plant(),
        keys.alive_supervisor(),
        keys.alive("exo-tool").unwrap(),
    ]);
    all
}

#[test]
fn default_layout() {
    let keys = Keys::default();
    assert_eq!(keys.prefix(), "rehabexos");
    let j1 = j(1);
    assert_eq!(keys.sensor(j1), "rehabexos/J1/sensor");
    assert_eq!(keys.command(j1), "rehabexos/J1/command");
    assert_eq!(keys.setpoint(j1), "rehabexos/J1/setpoint");
    assert_eq!(keys.state(j1), "rehabexos/J1/state");
    assert_eq!(keys.status(j1), "rehabexos/J1/status");
    assert_eq!(keys.info(j1), "rehabexos/J1/info");
    assert_eq!(keys.tune(j1), "rehabexos/J1/tune");
    assert_eq!(keys.joint(j1).tune, keys.tune(j1));
    assert_eq!(keys.every_joint(JointLeaf::Tune), "rehabexos/*/tune");
    assert_eq!(keys.plant_truth(j1), "rehabexos/plant/truth/J1");
    assert_eq!(keys.plant_truth_all(), "rehabexos/plant/truth/*");
    assert_eq!(keys.plant_status(), "rehabexos/plant/status");
    assert_eq!(keys.plant_info(), "rehabexos/plant/info");
    assert_eq!(keys.supervisor_command(), "rehabexos/supervisor/command");
    assert_eq!(keys.supervisor_status(), "rehabexos/supervisor/status");
    assert_eq!(keys.supervisor_info(), "rehabexos/supervisor/info");
    assert_eq!(keys.alive_agent(j1), "rehabexos/alive/J1");
    assert_eq!(keys.alive_plant(), "rehabexos/alive/plant");
    assert_eq!(keys.alive_supervisor(), "rehabexos/alive/supervisor");
    assert_eq!(keys.alive_all(), "rehabexos/alive/*");
    assert_eq!(keys.everything(), "rehabexos/**");
    assert_eq!(keys.every_joint(JointLeaf::Sensor), "rehabexos/*/sensor");
    assert_eq!(keys.joint(j1).sensor, keys.sensor(j1));
}

#[test]
fn every_key_is_canonical_and_found_by_the_prefix_wildcard() {
    let keys = Keys::default();
    let everything = ke(&keys.everything());
    let all = all_concrete_keys(&keys);
    for key in &all {
        let k = ke(key);
        // Canonical: zenoh would not rewrite it, so what we declare is what tools see.
        assert_eq!(k.as_str(), key);
        assert!(everything.includes(&k), "{key} not under {everything}");
        assert!(!key.contains('@'), "{key}");
    }
    // No two keys collide.
    let mut sorted = all.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), all.len());
}

#[test]
fn wildcards_select_exactly_what_they_say() {
    let keys = Keys::default();
    let all = all_concrete_keys(&keys);
    let matching = |pattern: &str| -> Vec<&String> {
        let p = ke(pattern);
        all.iter().filter(|k| p.includes(&ke(k))).collect()
    };
    let sensors = matching(&keys.every_joint(JointLeaf::Sensor));
    assert_eq!(sensors.len(), 5);
    assert!(sensors.iter().all(|k| k.ends_with("/sensor")));
    let truth = matching(&keys.plant_truth_all());
    assert_eq!(truth.len(), 5);
    let alive = matching(&keys.alive_all());
    assert_eq!(alive.len(), 5 + 3);
    // Statuses: every joint's plus the plant's and the supervisor's.
    assert_eq!(matching(&keys.every_joint(JointLeaf::Status)).len(), 5 + 2);
    // A wildcard over one joint's keys does not reach another joint's.
    let j1_keys = matching("rehabexos/J1/*");
    assert_eq!(j1_keys.len(), 7);
    assert!(j1_keys.iter().all(|k| k.starts_with("rehabexos/J1/")));
}

#[test]
fn keys_parse_back() {
    let keys = Keys::default();
    assert_eq!(keys.parse_alive(&keys.alive_agent(j(3))), Some("J3"));
    assert_eq!(keys.parse_alive(&keys.alive_plant()), Some(PLANT_PROCESS));
    assert_eq!(keys.parse_alive("rehabexos/alive/a/b"), None);
    assert_eq!(keys.parse_alive("other/alive/J1"), None);
    assert_eq!(keys.parse_alive("rehabexos/J1/state"), None);
    assert_eq!(keys.joint_of(&keys.state(j(2))), Some(j(2)));
    assert_eq!(keys.joint_of(&keys.plant_truth(j(4))), Some(j(4)));
    assert_eq!(keys.joint_of(&keys.alive_agent(j(1))), Some(j(1)));
    assert_eq!(keys.joint_of(&keys.plant_status()), None);
    assert_eq!(keys.joint_of(&keys.alive_supervisor()), None);
    assert_eq!(keys.joint_of("rehabexos2/J1/state"), None);
    assert_eq!(keys.joint_of("rehabexos/J1/state/extra"), None);
}

#[test]
fn multi_chunk_prefix() {
    let keys = Keys::new("lab2/rehabexos").unwrap();
    assert_eq!(keys.sensor(j(1)), "lab2/rehabexos/J1/sensor");
    assert_eq!(keys.joint_of("lab2/rehabexos/J1/sensor"), Some(j(1)));
    for key in all_concrete_keys(&keys) {
        assert_eq!(ke(&key).as_str(), key);
    }
}

#[test]
fn bad_prefixes_are_rejected() {
    for bad in [
        "",
        "/rehabexos",
        "rehabexos/",
        "a//b",
        "rehab*",
        "**",
        "a/*/b",
        "a/$*",
        "@rehabexos",
        "lab/@hidden",
        "re habexos",
        "a?b",
        "a#b",
        "tab\t",
    ] {
        let err: KeyError = Keys::new(bad).unwrap_err();
        assert_eq!(err.what, "prefix");
        assert!(err.to_string().contains("prefix"), "{err}");
    }
    let keys = Keys::default();
    for bad in ["", "a/b", "*", "@x", "x y"] {
        assert!(keys.alive(bad).is_err(), "{bad:?}");
    }
}
