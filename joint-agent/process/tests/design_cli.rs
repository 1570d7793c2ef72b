//! `joint-agent design` as a user runs it: the JSON fields, and one-line errors that name
//! the bad parameter.

#![allow(clippy::unwrap_used)]

use std::process::Command;

use joint_agent::report::DesignReport;

fn design(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .arg("design")
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn prints_paper_gains_and_discrete_design_as_json() {
    let out = design(&["--actuator", "ag1"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: DesignReport = serde_json::from_slice(&out.stdout).unwrap();
    let close = |key: &str, got: f64, paper: f64, tol: f64| {
        assert!(
            ((got - paper) / paper).abs() < tol,
            "{key}: {got} vs {paper}"
        );
    };
    close("k1", v.k1, -18.3, 0.02);
    close("k2", v.k2, -0.33, 0.02);
    close("k3", v.k3, -2.81, 0.02);
    close("k4", v.k4, 3.62, 0.02);
    assert_eq!(v.l.len(), 3);
    for (got, paper) in v.l.iter().zip([199.0, 19854.0, 289.0]) {
        assert!(((got - paper) / paper).abs() < 0.01);
    }
    assert_eq!(v.closed_loop_poles.len(), 2);
    assert_eq!(v.observer_poles.len(), 3);
    let d = &v.discrete;
    assert_eq!(d.period_s, 1e-3);
    assert_eq!(d.kw.len(), 2);
    assert_eq!(d.exogenous.len(), 2);
    assert_eq!(d.l.len(), 3);
}

#[test]
fn overrides_change_the_design() {
    let base: DesignReport = serde_json::from_slice(&design(&[]).stdout).unwrap();
    let out = design(&[
        "--jm",
        "2.0",
        "--jl",
        "1.0",
        "--k",
        "5000",
        "--c",
        "10",
        "--q1",
        "2000",
        "--q2",
        "0.2",
        "--w",
        "0.2",
        "--v",
        "1e5",
        "--period",
        "5e-4",
        "--actuator",
        "ag2",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: DesignReport = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.jm_kg_m2, 2.0);
    assert_eq!(v.q1, 2000.0);
    assert_eq!(v.discrete.period_s, 5e-4);
    assert_ne!(v.k1, base.k1);
}

#[test]
fn non_physical_input_fails_with_one_line_naming_the_parameter() {
    for (args, name) in [
        (vec!["--jm", "-1"], "--jm"),
        (vec!["--jl", "0"], "--jl"),
        (vec!["--k", "nan"], "--k"),
        (vec!["--c", "-0.5"], "--c"),
        (vec!["--q1", "-3"], "--q1"),
        (vec!["--q2", "inf"], "--q2"),
        (vec!["--w", "0"], "--w"),
        (vec!["--v", "-1e4"], "--v"),
        (vec!["--period", "0"], "--period"),
    ] {
        let out = design(&args);
        assert!(!out.status.success(), "{args:?} accepted");
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.contains(name), "{args:?}: {err}");
        assert!(out.stdout.is_empty());
    }
    let out = design(&["--actuator", "ag9"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ag9"));
}

/// `lqg-hi` designs with the actuator's `lqg_hi_tuning` (a larger k1 than the paper's
/// q1 = 500 gives), and an actuator without that table is refused by name.
#[test]
fn lqg_hi_uses_its_own_tuning_table_and_names_a_missing_one() {
    let paper = design(&["--actuator", "ag1"]);
    let hi = design(&["--actuator", "ag1", "--law", "lqg-hi"]);
    assert!(
        hi.status.success(),
        "{}",
        String::from_utf8_lossy(&hi.stderr)
    );
    let k1 = |o: &std::process::Output| {
        let v: DesignReport = serde_json::from_slice(&o.stdout).unwrap();
        v.k1
    };
    assert!(
        k1(&hi).abs() > 1.5 * k1(&paper).abs(),
        "{} vs {}",
        k1(&hi),
        k1(&paper)
    );
    let out = design(&["--actuator", "ag2", "--law", "lqg-hi"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("lqg_hi_tuning"), "{err}");
}

fn config_with_j1_law(law: &str) -> std::path::PathBuf {
    let text = protocol::config::EMBEDDED_CONFIG_TOML
        .replace("[joints.J1]\n", &format!("[joints.J1]\nlaw = \"{law}\"\n"));
    assert_ne!(
        text,
        protocol::config::EMBEDDED_CONFIG_TOML,
        "no [joints.J1] table to edit"
    );
    let path =
        std::env::temp_dir().join(format!("rehabexos-law-{law}-{}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    path
}

/// A joint's `law` in the configuration is what its agent runs when `--law` is not
/// given; an unknown name is refused at start-up, naming the key and the known laws.
#[test]
fn run_takes_its_law_from_the_joint_configuration() {
    let port = zenoh_driver::free_loopback_port().unwrap();
    let path = config_with_j1_law("lqg-hi");
    let out = Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .args(["run", "--joint", "J1", "--duration", "0.2", "--config"])
        .arg(&path)
        .args(["-l", &format!("tcp/127.0.0.1:{port}")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("law lqg-hi"), "{err}");
    let bad = config_with_j1_law("jtf9");
    let out = Command::new(env!("CARGO_BIN_EXE_joint-agent"))
        .args(["run", "--joint", "J1", "--duration", "0.2", "--config"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("joints.J1.law") && err.contains("lqg-hi"),
        "{err}"
    );
    std::fs::remove_file(path).unwrap();
    std::fs::remove_file(bad).unwrap();
}
