//! The same binaries across machines, by configuration alone: the supervised arm
//! (sim-plant, four joint-agents, the supervisor) with every process in a network
//! namespace of its own, standing for a compute node, joined by veth links to a Linux
//! bridge in a separate "switch" namespace:
//!
//! ```text
//!   plant 10.213.0.1   J1 10.213.0.11   J2 .12   J3 .13   J4 .14   supervisor 10.213.0.2
//!      eth0               eth0           eth0     eth0     eth0        eth0
//!       |                  |              |        |        |           |
//!   ----+------------------+--------------+--------+--------+-----------+----
//!                       br0 in the switch namespace (no address)
//! ```
//!
//! Each node has only its loopback and its `eth0` in 10.213.0.0/24, and no route
//! elsewhere: the processes can reach each other only over the veth links, not over
//! loopback nor through the test's own namespace. The plant listens on
//! `tcp/10.213.0.1:7448`; every other process connects to it and listens on its own
//! node's address (`-l tcp/<node>:0`), so gossip builds the direct mesh; multicast
//! scouting is off (the default). Checked: every process exits cleanly, the plant runs
//! every tick with no miss (before the last, see [`run_checked`]), the supervisor stays
//! running, no agent latches a fault, `ss` in the nodes shows the direct TCP links
//! between node addresses and nothing else, the transparency figures of `supervised.rs`
//! hold, and the trajectory is the one the same run gives on loopback.
//!
//! Needs root (`ip netns add`). If the namespaces cannot be made, the test fails with
//! the reason; built with `REHABEXOS_SKIP_NETNS=1` where they cannot be made
//! (`tests/build.rs` probes), it is ignored instead and reported as skipped.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use protocol::status::plant::RunSummary;
use protocol::status::supervisor::{SupervisorMode, SupervisorSummary};
use protocol::{Faults, Pacing};
use rehabexos_tests::netns::{Net, ip, net_or_panic};
use rehabexos_tests::system::{
    Node, Placement, PlantRow, System, SystemSpec, Transparency, agent_summary, by_joint, finish,
    read_trace, typed,
};

/// The plant's port on its node (the binaries' default hub port).
const HUB_PORT: u16 = 7448;

/// The established TCP connections in `netns`, as (local, peer) `address:port`.
fn established(netns: &str) -> Vec<(String, String)> {
    let out = ip(&["netns", "exec", netns, "ss", "-tnH", "state", "established"])
        .unwrap_or_else(|e| panic!("{e}"));
    out.lines()
        .filter_map(|line| {
            let mut ends = line.split_whitespace().filter(|f| f.contains(':'));
            Some((ends.next()?.to_owned(), ends.next()?.to_owned()))
        })
        .collect()
}

fn host(end: &str) -> &str {
    end.rsplit_once(':').map_or(end, |(h, _)| h)
}

/// What `ss` showed in the nodes while the system ran: the node pairs with a TCP
/// connection between their addresses, and every connection that was not between two
/// node addresses (loopback, or anything else).
#[derive(Default)]
struct Links {
    pairs: BTreeSet<(String, String)>,
    foreign: BTreeSet<String>,
}

/// Polls `ss` in every node (every 100 ms, at most `timeout`) until every pair in
/// `expected` has been seen connected.
fn watch_links(net: &Net, expected: &BTreeSet<(String, String)>, timeout: Duration) -> Links {
    let by_addr: BTreeMap<&str, &str> = net
        .nodes
        .iter()
        .map(|n| (n.addr.as_str(), n.name))
        .collect();
    let mut links = Links::default();
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline && !expected.is_subset(&links.pairs) {
        for node in &net.nodes {
            for (local, peer) in established(&node.netns) {
                match (by_addr.get(host(&local)), by_addr.get(host(&peer))) {
                    (Some(a), Some(b)) => {
                        links.pairs.insert(pair(a, b));
                    }
                    _ => {
                        links
                            .foreign
                            .insert(format!("{}: {local} <-> {peer}", node.name));
                    }
                }
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    links
}

fn pair(a: &str, b: &str) -> (String, String) {
    if a < b {
        (a.to_owned(), b.to_owned())
    } else {
        (b.to_owned(), a.to_owned())
    }
}

/// Runs the system to the end (`run` names it in messages), calling `during` once it has
/// started; checks that every process exited cleanly, the plant ran every tick with no
/// miss, the supervisor is still running and no agent latched a fault.
/// Returns the trace, the wall time from the start to the plant's exit, and what
/// `during` returned.
fn run_checked<T>(
    run: &str,
    spec: &SystemSpec,
    placement: Placement,
    during: impl FnOnce() -> T,
) -> (Vec<PlantRow>, Duration, T) {
    let started = Instant::now();
    let mut system = System::start_at(spec, placement);
    let seen = during();
    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(120));
    let wall = started.elapsed();
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    for (joint, proc) in &mut system.agents {
        let (agent, agent_err) = finish(proc.take().unwrap(), Duration::from_secs(30));
        let summary = agent_summary(&agent).core;
        assert_eq!(
            summary.faults_latched,
            Faults::NONE,
            "{joint}: {agent}\n{agent_err}"
        );
    }
    let plant_run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(plant_run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    assert_eq!(
        plant_run.supervisor.map(|s| s.counters.misses),
        Some(0),
        "{plant}\n{plant_err}"
    );
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}\n{sup_err}");
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = &plant_run.joints;
    assert_eq!(joints.len(), spec.joints.len(), "{plant}");
    let last = spec.ticks() - 1;
    for report in joints {
        let joint = report.joint.as_str();
        let misses = report.counters.misses;
        let held = held_ticks(&trace, joint);
        // No miss, the last tick's included: an agent that has answered its last sample
        // keeps its liveliness token until the plant has ended, so its last command
        // cannot be overtaken by the token's removal (which it was, 2 runs in 8, before).
        assert!(
            misses == 0 && held.is_empty(),
            "{run}: {joint}: {misses} misses, commands held at ticks {held:?} (last tick {last})\n{plant}\n{plant_err}"
        );
    }
    (trace, wall, seen)
}

/// The ticks at which the trace shows `joint`'s command held from the tick before, which
/// is what a miss does (a running regulator fed a noisy sensor never repeats a nonzero
/// torque exactly).
fn held_ticks(trace: &[PlantRow], joint: &str) -> Vec<u64> {
    let rows: Vec<&PlantRow> = trace.iter().filter(|r| r.joint == joint).collect();
    rows.windows(2)
        .filter(|w| w[1].tau_m_cmd_nm == w[0].tau_m_cmd_nm && w[1].tau_m_cmd_nm != 0.0)
        .map(|w| w[1].tick)
        .collect()
}

#[test]
#[cfg_attr(
    all(rehabexos_skip_netns, not(rehabexos_netns)),
    ignore = "needs network namespaces (root, iproute2, veth, bridge), which the build probe \
              could not make, and REHABEXOS_SKIP_NETNS=1 was set"
)]
fn supervised_arm_runs_across_network_namespaces() {
    let nodes = [
        ("plant", 1),
        ("supervisor", 2),
        ("j1", 11),
        ("j2", 12),
        ("j3", 13),
        ("j4", 14),
    ];
    // Outlives every system below: the processes are killed before their namespaces go.
    let net = net_or_panic(&nodes);
    for node in &net.nodes {
        // Nothing but loopback and the link to the switch.
        let links = ip(&["-n", &node.netns, "-o", "link"]).unwrap();
        let names: Vec<&str> = links
            .lines()
            .filter_map(|l| l.split(':').nth(1))
            .map(|n| n.trim().split('@').next().unwrap_or(""))
            .collect();
        assert_eq!(names, ["lo", "eth0"], "{}: {links}", node.name);
    }

    let dir = std::env::temp_dir().join(format!("rehabexos-netns-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = |name: &str| -> PathBuf { dir.join(name) };
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 4.0);
    spec.trace_csv = Some(csv("netns.csv"));

    let plant = net.node("plant");
    let hub = format!("tcp/{}:{HUB_PORT}", plant.addr);
    let agents: BTreeMap<String, Node> = spec
        .joints
        .iter()
        .map(|j| (j.clone(), net.member(&j.to_lowercase())))
        .collect();
    let placement = Placement {
        hub,
        prefix: format!("rxnet{}", std::process::id()),
        plant: Node {
            netns: Some(plant.netns.clone()),
            ..Node::default()
        },
        supervisor: net.member("supervisor"),
        agents,
        operator: net.member("supervisor"),
    };

    // The pairs that must talk directly: the plant with everyone (samples, commands,
    // ticks), the supervisor with every agent (setpoints, states).
    let mut expected = BTreeSet::new();
    for node in nodes.iter().map(|n| n.0).filter(|n| *n != "plant") {
        expected.insert(pair("plant", node));
        if node != "supervisor" {
            expected.insert(pair("supervisor", node));
        }
    }

    let (trace, netns_wall, links) = run_checked("namespaces", &spec, placement, || {
        watch_links(&net, &expected, Duration::from_secs(30))
    });
    let pairs: Vec<String> = links
        .pairs
        .iter()
        .map(|(a, b)| format!("{a}-{b}"))
        .collect();
    eprintln!("direct TCP links seen: {}", pairs.join(", "));
    assert!(
        links.foreign.is_empty(),
        "connections not between node addresses: {:?}",
        links.foreign
    );
    let missing: Vec<_> = expected.difference(&links.pairs).collect();
    assert!(missing.is_empty(), "no direct link between {missing:?}");

    // The physics: the transparency figures of supervised.rs, after the supervisor's
    // 1 s start-up ramp and the user's ramp-in.
    let from_tick = 2000;
    let joints = by_joint(&trace);
    for joint in &spec.joints {
        let t = joints
            .get(joint)
            .and_then(|rows| Transparency::of(rows, from_tick))
            .unwrap_or_else(|| panic!("{joint}: no rows after tick {from_tick}"));
        eprintln!("{joint}: {t}");
        t.assert_transparent(joint);
    }

    // The same spec on loopback. Lockstep makes the run independent of the network. A
    // setpoint goes from the supervisor to its agent directly while the plant waits for
    // the supervisor's tick, so it could arrive after the next sample; the agent now
    // waits for it (`SetpointAnswer`), and the runs have been bit for bit the same since.
    // Should that wait ever time out (500 ms, a stalled machine), the setpoint arrives one
    // sample later, which moves tau_l by under 0.005 Nm mid-run and 0.062 Nm at start-up.
    // So the trajectories are compared within a bound.
    let mut loopback = spec.clone();
    loopback.trace_csv = Some(csv("loopback.csv"));
    let (loop_trace, loop_wall, ()) =
        run_checked("loopback", &loopback, Placement::loopback(), || ());
    eprintln!(
        "wall time for {} s of plant time (start to the plant's exit): namespaces {:.2} s, loopback {:.2} s",
        spec.duration_s,
        netns_wall.as_secs_f64(),
        loop_wall.as_secs_f64()
    );
    assert_eq!(trace.len(), loop_trace.len());
    let last = spec.ticks() - 1;
    let (mut identical, mut compared, mut max_tau_l, mut max_theta) = (0, 0, 0.0_f64, 0.0_f64);
    for (a, b) in trace.iter().zip(&loop_trace).filter(|(a, _)| a.tick < last) {
        assert_eq!((a.tick, &a.joint), (b.tick, &b.joint));
        compared += 1;
        identical += usize::from(a == b);
        max_tau_l = max_tau_l.max((a.tau_l_nm - b.tau_l_nm).abs());
        max_theta = max_theta.max((a.theta_l_rad - b.theta_l_rad).abs());
    }
    eprintln!(
        "against loopback (ticks before the last): {identical} of {compared} rows bit for bit the same, \
         |tau_l| differs by at most {max_tau_l:.2e} Nm, theta_l by {max_theta:.2e} rad"
    );
    assert!(
        max_tau_l < 0.05,
        "tau_l differs from loopback by {max_tau_l} Nm"
    );
    assert!(
        max_theta < 1e-4,
        "theta_l differs from loopback by {max_theta} rad"
    );
    std::fs::remove_dir_all(&dir).ok();
}
