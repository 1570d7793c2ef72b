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
//! loopback nor through the test's own namespace.
//!
//! The system is deployed as an operator would (docs/deployment.md): one deployment file
//! for the six nodes, `exo-lab deploy check`, `deploy certs`, `deploy units`, and every
//! process started with `--deployment FILE --node NAME` (its run flags beside), so
//! every link is TLS with mutual authentication and the access control. The plant
//! listens on `tls/10.213.0.1:7448`; every other process connects to it and listens on
//! its own node's address and port, so gossip builds the direct mesh. A seventh
//! namespace, an intruder at 10.213.0.50 on the same switch, meanwhile puts setpoints
//! and e-stops and asks the operator queryable for an e-stop, over plain TCP and with a
//! certificate of another CA claiming the supervisor's name: none of it may arrive.
//!
//! Checked: every process exits cleanly, the plant runs every tick with no miss (before
//! the last, see [`run_checked`]), the supervisor stays running, no agent latches a
//! fault (an e-stop that arrived would latch one), `ss` in the nodes shows the direct
//! links between node addresses and nothing else, the transparency figures of
//! `supervised.rs` hold, and the trajectory is the one the same run gives on loopback
//! (an intruder's setpoint that arrived would move it).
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

/// The deployment file of the six nodes (the intruder is not in it): fixed ports, the
/// shipped role files, certificates in `dir/certs`, lockstep.
fn write_deployment(net: &Net, dir: &std::path::Path) -> PathBuf {
    let security = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security");
    let mut text = format!(
        "timing = \"lockstep\"\nscenario = \"arm-hold\"\nsecurity_dir = \"{}\"\n\
         certs_dir = \"certs\"\n",
        security.display()
    );
    for node in net.nodes.iter().filter(|n| n.name != "intruder") {
        text.push_str(&format!(
            "\n[[nodes]]\nname = \"{}\"\naddress = \"{}\"\n",
            node.name, node.addr
        ));
    }
    let processes = [
        ("plant", "plant", None, HUB_PORT),
        ("supervisor", "supervisor", None, 7449),
        ("agent", "j1", Some("J1"), 7451),
        ("agent", "j2", Some("J2"), 7452),
        ("agent", "j3", Some("J3"), 7453),
        ("agent", "j4", Some("J4"), 7454),
    ];
    for (run, node, joint, port) in processes {
        text.push_str(&format!(
            "\n[[processes]]\nrun = \"{run}\"\nnode = \"{node}\"\nport = {port}\n"
        ));
        if let Some(joint) = joint {
            text.push_str(&format!("joint = \"{joint}\"\n"));
        }
    }
    let file = dir.join("deployment.toml");
    std::fs::write(&file, text).unwrap();
    file
}

/// `exo-lab deploy check` (naming the missing CA), `deploy certs`, `deploy check` again
/// (clean), `deploy units` (one per process): the operator's path.
fn deploy_as_an_operator(file: &std::path::Path, dir: &std::path::Path) {
    let exo_lab = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_exo-lab"))
            .args(args)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let file = file.to_str().unwrap();
    let (ok, out, _) = exo_lab(&["deploy", "check", file]);
    assert!(!ok && out.contains("ca.pem"), "{out}");
    let (ok, out, err) = exo_lab(&["deploy", "certs", file]);
    assert!(ok, "{out}\n{err}");
    let (ok, out, err) = exo_lab(&["deploy", "check", file]);
    assert!(ok, "{out}\n{err}");
    let units = dir.join("units");
    let (ok, out, err) = exo_lab(&["deploy", "units", file, "--out", units.to_str().unwrap()]);
    assert!(ok, "{out}\n{err}");
    assert_eq!(out.lines().count(), 6, "{out}");
}

/// The intruder's attempts, in its namespace: plain TCP against the plant's TLS port,
/// and TLS with a certificate of another CA in the supervisor's name.
fn intrude(
    net: &Net,
    dir: &std::path::Path,
    hub: &str,
) -> Vec<(&'static str, rehabexos_tests::procs::Proc)> {
    let intruder = net.node("intruder");
    // Another CA's certificates, made the same way.
    let other = dir.join("other");
    std::fs::create_dir_all(&other).unwrap();
    let stranger = std::fs::read_to_string(dir.join("deployment.toml"))
        .unwrap()
        .replace("certs_dir = \"certs\"", "certs_dir = \"other-certs\"");
    std::fs::write(other.join("deployment.toml"), stranger).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["deploy", "certs"])
        .arg(other.join("deployment.toml"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let certs = other.join("other-certs");
    let security = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security");
    let plain_hub = hub.replacen("tls/", "tcp/", 1);
    let intrude = |extra: Vec<String>| {
        let mut cmd = std::process::Command::new("ip");
        cmd.args(["netns", "exec", &intruder.netns])
            .arg(env!("CARGO_BIN_EXE_exo-lab"))
            .args(["intrude", "--duration", "2"])
            .args(extra);
        cmd
    };
    let s = |v: &str| v.to_owned();
    let plain = intrude(vec![
        s("-e"),
        plain_hub,
        s("-l"),
        format!("tcp/{}:7460", intruder.addr),
        s("--insecure"),
    ]);
    let forged = intrude(vec![
        s("-c"),
        security
            .join("supervisor.json5")
            .to_string_lossy()
            .into_owned(),
        s("--tls-ca"),
        certs.join("ca.pem").to_string_lossy().into_owned(),
        s("--tls-cert"),
        certs.join("supervisor.pem").to_string_lossy().into_owned(),
        s("--tls-key"),
        certs.join("supervisor.key").to_string_lossy().into_owned(),
        s("-e"),
        hub.to_owned(),
        s("-l"),
        format!("tls/{}:7461", intruder.addr),
    ]);
    vec![
        (
            "plain TCP",
            rehabexos_tests::procs::Proc::spawn("intruder (plain TCP)", plain),
        ),
        (
            "another CA",
            rehabexos_tests::procs::Proc::spawn("intruder (another CA)", forged),
        ),
    ]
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
        ("intruder", 50),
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
    let hub = format!("tls/{}:{HUB_PORT}", plant.addr);
    let file = write_deployment(&net, &dir);
    deploy_as_an_operator(&file, &dir);
    let on = |name: &str| Node {
        netns: Some(net.node(name).netns.clone()),
        name: Some(name.to_owned()),
        ..Node::default()
    };
    let agents: BTreeMap<String, Node> = spec
        .joints
        .iter()
        .map(|j| (j.clone(), on(&j.to_lowercase())))
        .collect();
    let placement = Placement {
        hub: hub.clone(),
        prefix: protocol::DEFAULT_PREFIX.to_owned(),
        plant: on("plant"),
        supervisor: on("supervisor"),
        agents,
        operator: on("supervisor"),
        deployment: Some(file.clone()),
    };

    // The pairs that must talk directly: the plant with everyone (samples, commands,
    // ticks), the supervisor with every agent (setpoints, states).
    let mut expected = BTreeSet::new();
    for node in nodes
        .iter()
        .map(|n| n.0)
        .filter(|n| *n != "plant" && *n != "intruder")
    {
        expected.insert(pair("plant", node));
        if node != "supervisor" {
            expected.insert(pair("supervisor", node));
        }
    }

    let (trace, netns_wall, (links, intrusions)) =
        run_checked("namespaces", &spec, placement, || {
            let intruders = intrude(&net, &dir, &hub);
            let links = watch_links(&net, &expected, Duration::from_secs(30));
            let intrusions: Vec<String> = intruders
                .into_iter()
                .map(|(how, proc)| {
                    let (status, out, err) = proc.wait(Duration::from_secs(60));
                    assert!(
                        status.is_some_and(|s| s.success()),
                        "the intruder ({how}) failed: {out}\n{err}"
                    );
                    format!("{how}: {}", out.trim())
                })
                .collect();
            (links, intrusions)
        });
    for intrusion in &intrusions {
        eprintln!("intruder {intrusion}");
        assert!(
            intrusion.contains(r#""operator_replies":0"#),
            "the operator queryable answered an intruder: {intrusion}"
        );
    }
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
    let intruder_links: Vec<_> = links
        .pairs
        .iter()
        .filter(|(a, b)| a == "intruder" || b == "intruder")
        .collect();
    eprintln!("TCP connections of the intruder seen (TLS refuses them): {intruder_links:?}");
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
