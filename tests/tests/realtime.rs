//! `--rt-priority`: the whole system in real time with every process under SCHED_FIFO
//! (every thread, zenoh's included), and the refusal, with its reason, where the
//! privilege is missing. Where the build probe (`tests/build.rs`) finds SCHED_FIFO not
//! permitted, or no way to start a child without it, the tests that need it are ignored
//! (reported as skipped) with the reason.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::status::plant::RunSummary;
use rehabexos_tests::procs::{Proc, binary, free_port};
use rehabexos_tests::system::{System, SystemSpec, finish};
use zenoh_driver::realtime::thread_policy;

const SCHED_FIFO: u32 = 1;

/// Fails the test if this process may not use SCHED_FIFO at priority 7, the highest these
/// tests ask for (asked of `chrt`, which then exits). The build probe said it may; a
/// system that cannot start would say what changed less clearly than this.
fn require_fifo() {
    let permitted = Command::new("chrt")
        .args(["-f", "7", "true"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        permitted,
        "`chrt -f 7 true` fails now but succeeded in the build probe (tests/build.rs); \
         `touch tests/build.rs` to probe again"
    );
}

/// Whether this process is root with CAP_SYS_NICE in its bounding set, which its children
/// then hold whatever their RLIMIT_RTPRIO (as in `tests/build.rs`; unreadable counts as yes).
fn children_of_root_get_sys_nice() -> bool {
    const CAP_SYS_NICE: u32 = 23;
    let Ok(status) = std::fs::read_to_string("/proc/self/status") else {
        return true;
    };
    let field = |name: &str| status.lines().find_map(|l| l.strip_prefix(name));
    // Uid: real, effective, saved, filesystem.
    let root = field("Uid:").and_then(|v| v.split_whitespace().nth(1)) == Some("0");
    let bounding = field("CapBnd:").and_then(|v| u64::from_str_radix(v.trim(), 16).ok());
    root && bounding.is_none_or(|caps| caps & (1 << CAP_SYS_NICE) != 0)
}

/// Every thread of `pid` with its (policy, real-time priority).
fn threads(pid: u32) -> Vec<(u32, String, (u32, u32))> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    tasks
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter_map(|tid| {
            let name = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/comm")).ok()?;
            Some((tid, name.trim().to_owned(), thread_policy(pid, tid).ok()?))
        })
        .collect()
}

#[test]
#[cfg_attr(
    not(rehabexos_sched_fifo),
    ignore = "needs SCHED_FIFO at priority 7 (root, CAP_SYS_NICE or RLIMIT_RTPRIO >= 7): \
              `chrt -f 7 true` failed in the build probe"
)]
fn every_thread_of_every_process_runs_under_sched_fifo_with_rt_priority() {
    require_fifo();
    let priority = 7;
    let mut spec = SystemSpec::new("arm-hold", Pacing::RealTime, 3.0);
    spec.process_args = vec!["--rt-priority".to_owned(), priority.to_string()];
    let mut system = System::start(&spec);
    let mut procs: Vec<(String, u32)> = Vec::new();
    procs.push((
        "sim-plant".to_owned(),
        system.plant.as_ref().unwrap().id().unwrap(),
    ));
    procs.push((
        "supervisor".to_owned(),
        system.supervisor.as_ref().unwrap().id().unwrap(),
    ));
    for (joint, proc) in &system.agents {
        procs.push((joint.clone(), proc.as_ref().unwrap().id().unwrap()));
    }
    // A second in, each process has its zenoh runtime threads; every one must be FIFO at
    // the priority asked, none left behind.
    let started = Instant::now();
    let deadline = started + Duration::from_secs(20);
    let mut checked = Vec::new();
    while checked.len() < procs.len() && Instant::now() < deadline {
        for (name, pid) in &procs {
            if checked.contains(name) {
                continue;
            }
            let seen = threads(*pid);
            if seen.len() > 3 && started.elapsed() > Duration::from_secs(1) {
                let ordinary: Vec<_> = seen
                    .iter()
                    .filter(|(_, _, p)| *p != (SCHED_FIFO, priority))
                    .collect();
                assert!(
                    ordinary.is_empty(),
                    "{name}: threads not under SCHED_FIFO {priority}: {ordinary:?} (of {})",
                    seen.len()
                );
                eprintln!("{name}: {} threads, all SCHED_FIFO {priority}", seen.len());
                checked.push(name.clone());
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(checked.len(), procs.len(), "checked only {checked:?}");

    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(60));
    assert!(
        plant_err.contains(&format!("SCHED_FIFO at priority {priority}")),
        "{plant_err}"
    );
    let run: RunSummary = serde_json::from_value(plant.clone())
        .unwrap_or_else(|e| panic!("the plant's summary does not read: {e}\n{plant}"));
    assert_eq!(run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    // In real time the agents and the supervisor outlive the plant and see it go (a
    // latched StaleSensor, a stop for the lost plant); what counts here is that each
    // ran under SCHED_FIFO and exited cleanly.
    let (_, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    assert!(sup_err.contains("SCHED_FIFO at priority"), "{sup_err}");
    for (joint, proc) in &mut system.agents {
        let (_, err) = finish(proc.take().unwrap(), Duration::from_secs(30));
        assert!(err.contains("SCHED_FIFO at priority"), "{joint}: {err}");
    }
    // The loop ran: every joint's commands applied on most ticks of the 3 s.
    for report in &run.joints {
        let applied = report.counters.applied;
        assert!(applied > 2500, "{report:?}\n{plant_err}");
    }
}

#[test]
#[cfg_attr(
    not(rehabexos_drop_rt_privilege),
    ignore = "needs a child without SCHED_FIFO privilege: running as root with CAP_SYS_NICE \
              and no setpriv to drop it (build probe)"
)]
fn without_the_privilege_rt_priority_is_refused_with_the_reason() {
    // A root child gives up CAP_SYS_NICE (setpriv); anyone gets an RLIMIT_RTPRIO of 0.
    let drop_sys_nice = children_of_root_get_sys_nice();
    let setpriv = Command::new("setpriv")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        !drop_sys_nice || setpriv,
        "running as root with CAP_SYS_NICE and no setpriv to drop it, though the build \
         probe (tests/build.rs) found no need or a setpriv; `touch tests/build.rs` to probe again"
    );
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    // Each would join the system at `endpoint`; refused first, it never gets that far.
    let cases: [(&str, &[&str]); 3] = [
        (
            "sim-plant",
            &["run", "--scenario", "fig7", "--timing", "realtime", "-l"],
        ),
        (
            "joint-agent",
            &["run", "--joint", "J1", "--timing", "realtime", "-e"],
        ),
        ("supervisor", &["run", "-e"]),
    ];
    for (name, args) in cases {
        let mut cmd = Command::new("sh");
        cmd.args(["-c", "ulimit -r 0 && exec \"$@\"", "sh"]);
        if drop_sys_nice {
            cmd.args([
                "setpriv",
                "--inh-caps=-sys_nice",
                "--bounding-set=-sys_nice",
            ]);
        }
        cmd.arg(binary(name)).args(args).arg(&endpoint).args([
            "--duration",
            "1",
            "--rt-priority",
            "10",
        ]);
        let (status, out, err) = Proc::spawn(name, cmd).wait(Duration::from_secs(30));
        let status = status.expect("exits by itself");
        assert!(!status.success(), "{name}: {status}\n{out}\n{err}");
        for what in [
            "--rt-priority",
            "not permitted",
            "CAP_SYS_NICE",
            "RLIMIT_RTPRIO",
        ] {
            assert!(err.contains(what), "{name}: no {what:?} in: {err}");
        }
        // Refused before joining the system: nothing was opened.
        assert!(!err.contains("zenoh"), "{name}: {err}");
        eprintln!("{name}: {}", err.trim());
    }
}

/// The README's first command (`exo-lab launch`) with `--rt-priority`: `exo-lab launch` hands it to every
/// process, each says so, and the run ends cleanly with its summary.
#[test]
#[cfg_attr(
    not(rehabexos_sched_fifo),
    ignore = "needs SCHED_FIFO at priority 7 (root, CAP_SYS_NICE or RLIMIT_RTPRIO >= 7): \
              `chrt -f 7 true` failed in the build probe"
)]
fn exo_lab_launch_hands_rt_priority_to_every_process() {
    require_fifo();
    let port = free_port();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_exo-lab"));
    cmd.args(["launch", "arm-hold", "--duration", "2", "--json"])
        .args(["--hub-port", &port.to_string(), "--rt-priority", "4"]);
    let (status, out, err) = Proc::spawn("exo-lab launch", cmd).wait(Duration::from_secs(120));
    assert!(status.is_some_and(|s| s.success()), "{status:?}\n{err}");
    let expected = [
        "[sim-plant] sim-plant: SCHED_FIFO at priority 4",
        "[supervisor] supervisor: SCHED_FIFO at priority 4",
        "[J1] joint-agent J1: SCHED_FIFO at priority 4",
        "[J2] joint-agent J2: SCHED_FIFO at priority 4",
        "[J3] joint-agent J3: SCHED_FIFO at priority 4",
        "[J4] joint-agent J4: SCHED_FIFO at priority 4",
    ];
    for line in expected {
        assert!(err.contains(line), "no {line:?} in:\n{err}");
    }
    let report: rehabexos_tests::launch::LaunchReport =
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: no launch report in: {out}"));
    assert_eq!(report.failure, None, "{out}");
    assert_eq!(report.scenario, "arm-hold", "{out}");
}
