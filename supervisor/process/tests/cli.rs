//! The `supervisor` binary's offline commands, run as a user would.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::process::Command;

use arm_model::ArmModel;

fn supervisor(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_supervisor"))
        .args(args)
        .output()
        .unwrap()
}

/// `supervisor gravity --json`'s document: each actuated joint's gravity torque, Nm, by
/// name.
fn gravity_document(out: &std::process::Output) -> BTreeMap<String, f64> {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "supervisor gravity --json: {e}: {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// `supervisor gravity --json` agrees with an independent computation: minus the
/// gradient of the model's potential energy, by central differences.
#[test]
fn gravity_json_matches_the_energy_gradient() {
    let out = supervisor(&["gravity", "--q", "J1=0.3,J2=0.4,J3=0.2,J4=0.9", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tau_g_nm = gravity_document(&out);
    let arm = ArmModel::embedded_right_arm().unwrap();
    let q = [0.3, 0.4, 0.2, 0.9, 0.0];
    let h = 1e-6;
    for (i, joint) in ["J1", "J2", "J3", "J4"].iter().enumerate() {
        let (mut plus, mut minus) = (q, q);
        plus[i] += h;
        minus[i] -= h;
        let want = -(arm.potential_energy_j(&plus) - arm.potential_energy_j(&minus)) / (2.0 * h);
        let got = tau_g_nm[*joint];
        assert!((got - want).abs() < 1e-5, "{joint}: {got} vs {want}");
    }
    assert_eq!(tau_g_nm.len(), 4, "{tau_g_nm:?}");
}

#[test]
fn gravity_takes_the_passive_joint_when_given() {
    let a = supervisor(&[
        "gravity",
        "--q",
        "J1=0.3,J2=0.4,J3=0.2,J4=0.9,J5=0.0",
        "--json",
    ]);
    let b = supervisor(&[
        "gravity",
        "--q",
        "J1=0.3,J2=0.4,J3=0.2,J4=0.9,J5=1.0",
        "--json",
    ]);
    assert!(a.status.success() && b.status.success());
    let (a, b) = (gravity_document(&a), gravity_document(&b));
    // The handle's offset from the pronation axis moves with J5.
    assert_ne!(a["J4"], b["J4"]);
}

#[test]
fn bad_poses_are_refused_by_name() {
    for (q, needle) in [
        ("J1=0,J2=0,J3=0", "J4"),
        ("J1=0,J2=0,J3=0,J4=0,J7=1", "J7"),
        ("J1=0,J2=x,J3=0,J4=0", "J2=x"),
        ("J1=0,J2=NaN,J3=0,J4=0", "J2"),
        ("J1=0,J1=1,J2=0,J3=0,J4=0", "twice"),
    ] {
        let out = supervisor(&["gravity", "--q", q, "--json"]);
        assert!(!out.status.success(), "{q}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{q}: {err}");
    }
}

#[test]
fn operator_command_without_a_system_says_where_it_looked() {
    // A prefix nobody uses, so a supervisor of another test cannot answer.
    let out = supervisor(&[
        "estop",
        "--timeout-ms",
        "300",
        "--prefix",
        "rehabexos-cli-test-nobody",
        "-e",
        "tcp/127.0.0.1:1",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    // Nothing listens there: the tool (a zenoh client of the hub) says where it looked.
    assert!(
        err.contains("nothing answered at") && err.contains("tcp/127.0.0.1:1"),
        "{err}"
    );
}

#[test]
fn operator_command_with_a_hub_but_no_supervisor_says_so() {
    let prefix = "rehabexos-cli-test-hub-only";
    let endpoint = format!(
        "tcp/127.0.0.1:{}",
        zenoh_driver::free_loopback_port().unwrap()
    );
    // The hub alone (as the plant would be), with nobody serving the operator key.
    let hub = zenoh_driver::ZenohArgs {
        listen: vec![endpoint.clone()],
        prefix: prefix.to_owned(),
        ..zenoh_driver::ZenohArgs::default()
    }
    .open(zenoh_driver::Role::Hub)
    .unwrap();
    let out = supervisor(&[
        "estop",
        "--timeout-ms",
        "300",
        "--prefix",
        prefix,
        "-e",
        &endpoint,
    ]);
    drop(hub);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no supervisor answered"), "{err}");
}
