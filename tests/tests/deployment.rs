//! A deployment file end to end, as an operator uses it: `exo-lab deploy check` names
//! what is missing, `deploy certs` makes the CA and the identities' certificates in
//! Rust, `deploy check` then passes, `deploy show` prints each command line, and the
//! supervised arm runs in lockstep from `--deployment FILE --node NAME` alone, every
//! link TLS with mutual authentication and the ACL (each status says `secured`); the
//! operator's tools on the station node reach the supervisor the same way.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use protocol::status::LinkSecurity;
use protocol::status::plant::RunSummary;
use protocol::status::supervisor::{SupervisorMode, SupervisorSummary};
use rehabexos_tests::procs::{Proc, binary};
use rehabexos_tests::system::{finish, typed};

const TICKS: u64 = 2000;

fn exo_lab(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(args)
        .output()
        .expect("running exo-lab");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The arm on this machine's loopback, on free ports, in lockstep: each process's run
/// flags are in the file's `args`, so its command line is the deployment alone.
fn write_deployment(dir: &Path) -> PathBuf {
    let port = |_: &str| zenoh_driver::free_loopback_port().unwrap();
    let security = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security");
    let lockstep = r#"["--lockstep-timeout-ms", "5000", "--summary""#;
    let mut text = format!(
        r#"prefix = "rehabexos"
timing = "lockstep"
scenario = "arm-hold"
security_dir = "{}"
certs_dir = "certs"

[[nodes]]
name = "local"
address = "127.0.0.1"

[[processes]]
run = "plant"
node = "local"
port = {}
args = {lockstep}, "--supervisor-every", "4", "--max-ticks", "{TICKS}", "--wait-for-agents-ms", "30000"]

[[processes]]
run = "supervisor"
node = "local"
port = {}
args = {lockstep}, "--until-tick", "{}"]

[[processes]]
run = "operator"
node = "local"
"#,
        security.display(),
        port("plant"),
        port("supervisor"),
        TICKS - 4
    );
    for joint in ["J1", "J2", "J3", "J4"] {
        let friction = if joint == "J3" {
            ""
        } else {
            r#", "--friction-model""#
        };
        text.push_str(&format!(
            r#"
[[processes]]
run = "agent"
joint = "{joint}"
node = "local"
port = {}
args = {lockstep}, "--state-every", "4", "--max-samples", "{TICKS}"{friction}]
"#,
            port(joint)
        ));
    }
    let path = dir.join("deployment.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn the_arm_runs_secured_from_one_deployment_file_after_deploy_check_and_certs() {
    let dir = std::env::temp_dir().join(format!("rehabexos-deployment-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = write_deployment(&dir);
    let file_arg = file.to_str().unwrap();

    let (ok, out, err) = exo_lab(&["deploy", "check", file_arg]);
    assert!(!ok, "no certificates yet, yet the check passed: {out}");
    assert!(
        out.contains("ca.pem") && out.contains("deploy certs"),
        "{out}\n{err}"
    );
    let (ok, out, err) = exo_lab(&["deploy", "certs", file_arg]);
    assert!(ok, "{out}\n{err}");
    assert!(
        out.contains("a new CA") && out.contains("agent-J4"),
        "{out}"
    );
    let (ok, out, err) = exo_lab(&["deploy", "check", file_arg]);
    assert!(ok, "{out}\n{err}");
    let (ok, shown, err) = exo_lab(&["deploy", "show", file_arg, "--node", "local"]);
    assert!(ok, "{err}");
    let lines: Vec<&str> = shown.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(lines.len(), 7, "{shown}");
    assert!(lines.iter().all(|l| l.contains("--tls-cert")), "{shown}");

    let node = |program: &str, joint: Option<&str>| {
        let mut cmd = Command::new(binary(program));
        cmd.args(["run", "--deployment", file_arg, "--node", "local"]);
        if let Some(joint) = joint {
            cmd.args(["--joint", joint]);
        }
        cmd
    };
    let started = std::time::Instant::now();
    let plant = Proc::spawn("sim-plant", node("sim-plant", None));
    let supervisor = Proc::spawn("supervisor", node("supervisor", None));
    let mut agents: Vec<(String, Proc)> = ["J1", "J2", "J3", "J4"]
        .iter()
        .map(|j| {
            (
                j.to_string(),
                Proc::spawn(&format!("joint-agent {j}"), node("joint-agent", Some(j))),
            )
        })
        .collect();
    // The operator's station, from the same file: the supervisor's status over TLS.
    let mut status = None;
    for _ in 0..100 {
        let out = Command::new(binary("supervisor"))
            .args([
                "status",
                "--json",
                "--deployment",
                file_arg,
                "--node",
                "local",
            ])
            .output()
            .unwrap();
        if out.status.success() {
            status = Some(String::from_utf8_lossy(&out.stdout).into_owned());
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    eprintln!(
        "the operator's status answered after {:?}",
        started.elapsed()
    );
    let (plant_out, plant_err) = finish(plant, Duration::from_secs(240));
    eprintln!("the plant ended after {:?}", started.elapsed());
    let (sup_out, sup_err) = finish(supervisor, Duration::from_secs(60));
    for (joint, agent) in agents.drain(..) {
        let (out, err) = finish(agent, Duration::from_secs(60));
        assert!(!out.is_null(), "{joint}: no summary\n{err}");
    }
    let run: RunSummary = typed("the plant's summary", &plant_out);
    assert_eq!(run.ticks, TICKS, "{plant_out}\n{plant_err}");
    for joint in &run.joints {
        assert_eq!(joint.counters.misses, 0, "{joint:?}");
    }
    let sup = typed::<SupervisorSummary>("the supervisor's summary", &sup_out).status;
    assert_eq!(sup.mode, SupervisorMode::Running, "{sup_out}\n{sup_err}");
    assert_eq!(sup.links, Some(LinkSecurity::Secured), "{sup_out}");
    let status = status.expect("the operator's `supervisor status` never answered");
    assert!(status.contains(r#""links":"secured""#), "{status}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `exo-lab launch --secure`: the local system with certificates made on the spot, every
/// process on TLS with mutual authentication and the ACL (the supervisor says so), and
/// the certificates gone with the run.
#[test]
fn launch_secure_runs_the_system_on_certificates_made_on_the_spot() {
    let port = zenoh_driver::free_loopback_port().unwrap().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args([
            "launch",
            "arm-hold",
            "--duration",
            "2",
            "--secure",
            "--json",
        ])
        .args(["--hub-port", &port, "--every", "100"])
        .output()
        .expect("running exo-lab launch");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let report: rehabexos_tests::launch::LaunchReport =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}\n{stderr}"));
    let sup = report
        .summaries
        .supervisor
        .unwrap_or_else(|| panic!("no supervisor summary: {stdout}\n{stderr}"));
    assert_eq!(sup.links, Some(LinkSecurity::Secured), "{stdout}");
    let made = stderr
        .lines()
        .find_map(|l| {
            l.split(" in ")
                .nth(1)
                .filter(|_| l.contains("certificates for"))
        })
        .unwrap_or_else(|| panic!("no certificates said: {stderr}"));
    assert!(
        !Path::new(made.trim()).exists(),
        "the run's certificates outlived it: {made}"
    );
    let run = report
        .summaries
        .plant
        .unwrap_or_else(|| panic!("no plant summary: {stdout}\n{stderr}"));
    assert!(run.ticks > 0, "{stdout}");
}
