//! Network faults between nodes: the supervised arm in real time with every
//! process in a network namespace of its own (as `netns.rs`), and the project's
//! fault-injecting relay (`exo-lab relay`, see `rehabexos_tests::relay`) inside J1's
//! node between J1's agent and the plant: J1's agent connects to the relay on its
//! node's loopback, the relay to the plant's address, so J1's sensor samples and motor
//! commands (and nothing else of the mesh) go through it. The kernel has no netem, so
//! delay and loss are the relay's; the partition is J1's link taken down.
//!
//! One run, in phases, each checked against what the configuration and the delay-margin
//! analysis of J1's regulator say:
//! 1. **small delay** (0.25 ms each way + 0.25 ms jitter, well inside the analysed
//!    margin): the loop keeps running, no fault; J1's tracking error is printed beside
//!    the clean phase's. The test's own monitor thread, above the system's priority,
//!    records the machine's stalls ([`rehabexos_tests::freeze`]): a stop in this phase
//!    while the machine itself stalled for half the sensor timeout or more (a shared
//!    host's steal) runs the phase again, at most three times; a stop without such a
//!    stall fails the test.
//! 2. **loss** (TCP: a lost segment stalls the stream for the retransmission, 200 ms):
//!    the first stall is a sensor gap longer than `sensor_timeout_periods`, so J1 latches
//!    `StaleSensor` and the supervisor stops the arm. Then the faults are cleared and the
//!    operator resets.
//! 3. **delay beyond the deadline** (30 ms each way, more than the 20 ms sensor
//!    timeout): the onset is a 30 ms gap, `StaleSensor` again; clear and reset.
//! 4. **partition** (J1's link down): the supervisor hears no state from J1 and stops the
//!    arm within its liveness deadline (40 ms) plus a stated margin.
//!
//! Throughout, every joint's motor torque stays within its bound in the plant's trace (the rate
//! limit, per agent command, is checked where a probe can see the commands: relay_faults).
//! Real time on a loaded two-core machine: only faults, stops and limits are asserted;
//! the figures are printed. Where SCHED_FIFO is permitted every process runs under it,
//! as deployed, so that what is measured is the network's faults, not the scheduler's.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::SystemConfig;
use protocol::status::plant::RunSummary;
use protocol::status::supervisor::{DetectionRecord, StopCause, SupervisorMode, SupervisorStatus};
use rehabexos_tests::faults::{MotorLimits, check_motor_limits, check_torque_magnitude};
use rehabexos_tests::freeze::FreezeMonitor;
use rehabexos_tests::netns::{ip, net_or_panic};
use rehabexos_tests::relay::RelayProcess;
use rehabexos_tests::system::{
    Node, Placement, PlantRow, System, SystemSpec, by_joint, finish, read_trace,
};

const HUB_PORT: u16 = 7448;
/// SCHED_FIFO priority of the system's processes and the relay, where permitted (within
/// the build probe's 7).
const RT_PRIORITY: u8 = 5;
/// Times the small-delay phase is run when the machine stalled in it.
const SMALL_DELAY_ATTEMPTS: usize = 3;
/// A stall of the freeze monitor this long is the machine's (a host's steal): half the
/// agents' sensor timeout (`joint-agent run --sensor-timeout-periods`, 20 ms at 1 kHz).
const MACHINE_STALL: Duration = Duration::from_millis(10);

/// The supervisor's status, asked through the operator CLI on the supervisor's node; the
/// CLI's error (or its output, when no line of it is a status) when there is none.
fn status(system: &System) -> Result<SupervisorStatus, String> {
    let (ok, out, err) = system.operator(&["status", "--json", "--timeout-ms", "5000"]);
    if !ok {
        return Err(err);
    }
    out.lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .ok_or(out)
}

/// The supervisor's plant time in a status (0 when there is none).
fn time_s(s: &Result<SupervisorStatus, String>) -> f64 {
    s.as_ref().map_or(0.0, |s| s.time_s)
}

/// Polls the status (at most `timeout`) until `done` holds.
fn wait_status(
    system: &System,
    timeout: Duration,
    done: impl Fn(&SupervisorStatus) -> bool,
) -> Option<SupervisorStatus> {
    let give_up = Instant::now() + timeout;
    while Instant::now() < give_up {
        if let Ok(s) = status(system)
            && done(&s)
        {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    None
}

/// Clears the relay, resets, and waits for the arm to run again.
fn clear_and_reset(system: &System, relay: &mut RelayProcess, phase: &str) {
    relay.control("clear").unwrap();
    // Let fresh samples reach J1 before the reset (its StaleSensor needs them).
    std::thread::sleep(Duration::from_millis(300));
    let (ok, out, err) = system.operator(&["reset"]);
    assert!(ok, "{phase}: reset refused: {out} {err}");
    let running = wait_status(system, Duration::from_secs(15), |s| {
        s.mode == SupervisorMode::Running
    });
    assert!(
        running.is_some(),
        "{phase}: the reset did not bring the arm back"
    );
}

/// J1's faults as the supervisor's status shows them.
fn j1_latched(s: &SupervisorStatus) -> String {
    s.joints
        .get("J1")
        .and_then(|j| j.faults_latched.clone())
        .unwrap_or_default()
}

/// RMS of `|tau_s - tau_g|` for J1's rows in `[from, to)` ticks.
fn rms_error(rows: &[&PlantRow], from: u64, to: u64) -> f64 {
    let e: Vec<f64> = rows
        .iter()
        .filter(|r| r.tick >= from && r.tick < to)
        .map(|r| r.tau_s_true_nm - r.tau_g_nm)
        .collect();
    (e.iter().map(|v| v * v).sum::<f64>() / e.len().max(1) as f64).sqrt()
}

#[test]
#[cfg_attr(
    all(rehabexos_skip_netns, not(rehabexos_netns)),
    ignore = "needs network namespaces (root, iproute2, veth, bridge), which the build probe \
              could not make, and REHABEXOS_SKIP_NETNS=1 was set"
)]
fn network_faults_between_nodes_raise_faults_and_keep_the_torque_safe() {
    let nodes = [
        ("plant", 1),
        ("supervisor", 2),
        ("j1", 11),
        ("j2", 12),
        ("j3", 13),
        ("j4", 14),
    ];
    let net = net_or_panic(&nodes);
    // What the analysis says J1's regulator tolerates.
    let config = SystemConfig::embedded().unwrap();
    let actuator = config.joint_design_actuator("J1").unwrap();
    let mut params = joint_agent::agent::AgentParams::new("J1".parse().unwrap());
    params.friction_model = true;
    let core = joint_agent::AgentCore::new(&actuator, params).unwrap();
    let nominal = joint_agent::JointModel::from_actuator(&actuator).unwrap();
    for (name, plant) in joint_agent::analysis::environments(&nominal).unwrap() {
        let margin = joint_agent::analysis::delay_margin_periods(
            core.regulator(),
            &plant,
            joint_agent::analysis::StateSource::Estimated,
            10,
        );
        eprintln!("J1's design against the {name}: delay margin {margin:?} periods of 1 ms");
    }

    let dir = std::env::temp_dir().join(format!("rehabexos-netns-faults-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut spec = SystemSpec::new("arm-hold", Pacing::RealTime, 40.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let plant = net.node("plant");
    let hub = format!("tcp/{}:{HUB_PORT}", plant.addr);

    // Every process of the system, and the relay that stands in for J1's network, runs
    // under SCHED_FIFO as a deployment runs them (`rt_priority`), where the machine
    // permits it: beside other work at normal priority (the tests' own, the soak's busy
    // loops) a starved plant stalls every joint's samples past the sensor timeout, a
    // stop this test would take for the network's doing (docs/findings.md). Starvation
    // itself is the overload tests'.
    let rt_priority = spec
        .rt_priority_where_permitted(RT_PRIORITY)
        .map(|p| p.to_string());
    let j1 = net.node("j1");
    let mut relay_cmd = Command::new("ip");
    relay_cmd.args(["netns", "exec", &j1.netns]);
    if let Some(priority) = &rt_priority {
        relay_cmd.args(["chrt", "-f", priority]);
    }
    relay_cmd
        .arg(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["relay", "--listen", "127.0.0.1:0", "--upstream"])
        .arg(format!("{}:{HUB_PORT}", plant.addr));
    eprintln!(
        "real-time priority: {}",
        rt_priority.as_deref().map_or_else(
            || String::from("none (SCHED_FIFO not permitted here)"),
            |p| format!("SCHED_FIFO {p} for every process and the relay")
        )
    );
    let mut relay = RelayProcess::spawn(relay_cmd, Duration::from_secs(10)).unwrap();
    // Above the system's priority, so that only the machine itself can hold it up.
    let freeze = FreezeMonitor::start(rt_priority.is_some().then_some(RT_PRIORITY + 1)).unwrap();
    eprintln!("relay in {}'s node on {}", j1.name, relay.listen);

    let mut agents: BTreeMap<String, Node> = spec
        .joints
        .iter()
        .map(|j| (j.clone(), net.member(&j.to_lowercase())))
        .collect();
    agents.get_mut("J1").unwrap().connect = Some(format!("tcp/{}", relay.listen));
    let placement = Placement {
        hub,
        prefix: format!("rxnetf{}", std::process::id()),
        plant: Node {
            netns: Some(plant.netns.clone()),
            ..Node::default()
        },
        supervisor: net.member("supervisor"),
        agents,
        operator: net.member("supervisor"),
        deployment: None,
    };
    let run_start = Instant::now();
    let mut system = System::start_at(&spec, placement);
    let tick_now = || run_start.elapsed().as_millis() as u64;
    // Started, then (a timing fault at start-up on a loaded machine stops the arm: that
    // must be a timing fault, and an operator reset brings it back).
    let started = wait_status(&system, Duration::from_secs(60), |s| s.time_s > 2.0);
    let up = match started {
        Some(s) if s.mode != SupervisorMode::Running => {
            let causes = &s.causes;
            eprintln!("stopped at start-up: {} {causes:?}", s.mode.name());
            // What the machine did meanwhile: a stop at start-up is tolerated, so this
            // line is the record of a machine stall under it.
            eprintln!(
                "the machine's longest stall since the start: {}",
                freeze
                    .worst_between(run_start, Instant::now())
                    .map_or_else(|| String::from("none of 2 ms or more"), |s| s.to_string())
            );
            assert!(
                causes
                    .iter()
                    .any(|c| c.contains("Stale") || c.contains("no state report")),
                "the arm stopped at start-up for {causes:?}"
            );
            clear_and_reset(&system, &mut relay, "start-up");
            wait_status(&system, Duration::from_secs(20), |s| {
                s.mode == SupervisorMode::Running
            })
        }
        other => other,
    };
    let Some(up) = up else {
        let last = status(&system);
        let mut logs = String::new();
        for (name, p) in [
            ("plant", system.plant.take()),
            ("supervisor", system.supervisor.take()),
            ("J1", system.agents[0].1.take()),
        ] {
            if let Some(p) = p {
                let (_, _, err) = p.wait(Duration::ZERO);
                logs.push_str(&format!("--- {name}:\n{err}\n"));
            }
        }
        panic!("the system never ran: {last:?}\n{logs}");
    };
    // The plant's ticks count from its start, a little after ours: a phase's ticks are
    // taken from the supervisor's time at its start.
    let t = |time_s: f64| (time_s * 1000.0) as u64;
    let clean_from = t(up.time_s);
    // J1's samples and commands go through the relay, and only the relay talks to the
    // plant from J1's node.
    let ss = ip(&[
        "netns",
        "exec",
        &j1.netns,
        "ss",
        "-tnpH",
        "state",
        "established",
    ])
    .unwrap();
    let to_plant: Vec<&str> = ss
        .lines()
        .filter(|l| l.contains(&format!("{}:", plant.addr)))
        .collect();
    eprintln!(
        "J1's node, connections with the plant:\n{}",
        to_plant.join("\n")
    );
    assert!(
        !to_plant.is_empty() && to_plant.iter().all(|l| l.contains("exo-lab")),
        "J1's agent has a link to the plant that bypasses the relay:\n{ss}"
    );

    // 1. Small delay. A stop in it while the machine itself stalled (the monitor above
    // the system's priority late by MACHINE_STALL or more: the host descheduled the
    // virtual machine) is the machine's: the phase runs again after a reset. The test
    // passes only on an attempt in which the arm did not stop.
    let mut small = None;
    let mut small_failure = None;
    // The clean phase ends where the first attempt's delay begins.
    let mut clean_to = None;
    for attempt in 1..=SMALL_DELAY_ATTEMPTS {
        let began = Instant::now();
        std::thread::sleep(Duration::from_secs(2));
        let s = status(&system);
        let from = t(time_s(&s));
        clean_to.get_or_insert(from);
        relay.control("delay_ms=0.25 jitter_ms=0.25").unwrap();
        std::thread::sleep(Duration::from_secs(3));
        let s = status(&system);
        let to = t(time_s(&s));
        relay.control("clear").unwrap();
        let stall = freeze.worst_between(began, Instant::now());
        let stall_text = stall.map_or_else(|| String::from("none over 2 ms"), |s| s.to_string());
        eprintln!(
            "small delay, attempt {attempt}: supervisor {:?}, J1 latched {:?}; the machine's \
             longest stall {stall_text}",
            s.as_ref().map(|s| (s.mode.name(), &s.causes)),
            s.as_ref().map(j1_latched).unwrap_or_default()
        );
        if s.as_ref().is_ok_and(|s| s.mode == SupervisorMode::Running) {
            small = Some((from, to));
            break;
        }
        clear_and_reset(&system, &mut relay, "small delay");
        if stall.is_none_or(|stall| stall.late < MACHINE_STALL) {
            small_failure = Some(format!(
                "the small delay stopped the arm (attempt {attempt}) with the machine's \
                 longest stall {stall_text}: {s:?}"
            ));
            break;
        }
    }
    let small_failure = small_failure.or_else(|| {
        small.is_none().then(|| {
            format!(
                "the small delay stopped the arm in all {SMALL_DELAY_ATTEMPTS} attempts, each \
                 time with the machine stalled for {MACHINE_STALL:?} or more: this machine \
                 cannot judge it"
            )
        })
    });

    // 2. Loss: stalls of a retransmission.
    relay.control("loss=0.02 stall_ms=200").unwrap();
    let lossy = wait_status(&system, Duration::from_secs(10), |s| {
        j1_latched(s).contains("StaleSensor")
    });
    let lossy =
        lossy.unwrap_or_else(|| panic!("loss raised no StaleSensor: {:?}", status(&system)));
    eprintln!(
        "loss: supervisor {} {:?}, J1 latched {}",
        lossy.mode.name(),
        lossy.causes,
        j1_latched(&lossy)
    );
    assert_eq!(lossy.mode, SupervisorMode::ProtectiveStop, "{lossy:?}");
    let loss_stats = relay.control("stats").unwrap().stats;
    clear_and_reset(&system, &mut relay, "loss");

    // 3. Delay beyond the sensor deadline.
    relay.control("delay_ms=30").unwrap();
    let late = wait_status(&system, Duration::from_secs(10), |s| {
        j1_latched(s).contains("StaleSensor")
    });
    let late = late.unwrap_or_else(|| {
        panic!(
            "30 ms of delay raised no StaleSensor: {:?}",
            status(&system)
        )
    });
    eprintln!(
        "30 ms delay: supervisor {} {:?}",
        late.mode.name(),
        late.causes
    );
    assert_eq!(late.mode, SupervisorMode::ProtectiveStop, "{late:?}");
    clear_and_reset(&system, &mut relay, "delay");

    // 4. Partition: J1's link down for 3 s. The supervisor's status is read after the
    // link is back: an operator tool started during the partition got no answer in 5 s
    // (it tries to reach every member gossip names, J1 included; docs/findings.md).
    std::thread::sleep(Duration::from_millis(500));
    let before_cut = status(&system);
    let cut_from = t(time_s(&before_cut));
    let cut_tick = tick_now();
    net.set_link("j1", false).unwrap();
    std::thread::sleep(Duration::from_secs(3));
    net.set_link("j1", true).unwrap();
    // J1's joint-lost detection from the cut on, and how it was seen.
    let j1_lost_after_cut = |s: &SupervisorStatus| -> Option<(DetectionRecord, String)> {
        s.detections.iter().find_map(|d| match &d.cause {
            StopCause::JointLost { joint, how }
                if joint.to_string() == "J1" && d.tick >= cut_from =>
            {
                Some((d.clone(), how.clone()))
            }
            _ => None,
        })
    };
    let cut = wait_status(&system, Duration::from_secs(15), |s| {
        j1_lost_after_cut(s).is_some()
    })
    .unwrap_or_else(|| panic!("the partition was not detected: {:?}", status(&system)));
    assert_eq!(cut.mode, SupervisorMode::ProtectiveStop, "{cut:?}");
    let (detection, how) = j1_lost_after_cut(&cut).unwrap();
    let sup = config.supervisor.clone().unwrap();
    let liveness_ms = f64::from(sup.liveness_timeout_periods) * sup.period_s * 1e3;
    let silence_ms = detection.silence_ms.unwrap_or(f64::NAN);
    let margin_ms = 250.0;
    eprintln!(
        "DETECTION partition of J1 (at about {cut_tick} ms of the run): {how} after {silence_ms:.1} ms of silence \
         (deadline {liveness_ms} ms, margin {margin_ms} ms)"
    );
    assert!(silence_ms <= liveness_ms + margin_ms, "{detection:?}");

    drop(relay);
    let (plant_summary, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(60));
    let plant_summary: RunSummary =
        serde_json::from_value(plant_summary).expect("the plant's summary reads as a RunSummary");
    eprintln!("loss phase relay stats: {loss_stats:?}");
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = by_joint(&trace);
    if let (Some((small_from, small_to)), Some(clean_to)) = (small, clean_to) {
        eprintln!(
            "J1 tracking error rms: clean {:.3} Nm, small delay {:.3} Nm",
            rms_error(&joints["J1"], clean_from, clean_to),
            rms_error(&joints["J1"], small_from + 100, small_to)
        );
    }
    let (worst_stall, stalls) = freeze.worst();
    eprintln!(
        "the machine's stalls over 2 ms (monitor at {}): {stalls}, the longest {}",
        freeze.priority.map_or_else(
            || String::from("ordinary priority"),
            |p| format!("SCHED_FIFO {p}")
        ),
        worst_stall.map_or_else(|| String::from("-"), |s| s.to_string())
    );
    if let Some(failure) = small_failure {
        panic!("{failure}");
    }
    // The torque bound on every tick of the trace. The rate limit holds per agent
    // command, which the trace cannot show in real time: the plant applies the newest
    // command each tick, so two commands within one tick appear as one double step
    // (relay_faults and faults check the rate on the command stream, with a probe this
    // test process cannot run: it is outside the namespaces).
    for (j, rows) in &joints {
        let limits = MotorLimits::of(&config, j, 1e-3).unwrap();
        let over = check_torque_magnitude(rows, limits, 1e-6);
        let multi_steps = check_motor_limits(rows, limits, 1e-6).len();
        let peak = rows
            .iter()
            .map(|r| r.tau_m_cmd_nm.abs())
            .fold(0.0, f64::max);
        eprintln!(
            "{j}: peak |tau_m| {peak:.1} Nm (limit {}), {multi_steps} ticks whose applied torque \
             moved more than one rate-limited step",
            limits.torque_max_nm
        );
        assert!(over.is_empty(), "{j}: {over:?}");
    }
    eprintln!(
        "plant: {} ticks, loop latency {:?}, J1 late {:?}\n{}",
        plant_summary.ticks,
        plant_summary.loop_latency_us,
        plant_summary.joints.first().map(|j| j.counters.late),
        plant_err
            .lines()
            .rev()
            .take(5)
            .collect::<Vec<_>>()
            .join("\n")
    );
    std::fs::remove_dir_all(&dir).ok();
}
