//! `exo-lab bench-loop --deployment`: the deployment's own figures, in a run of the
//! supervised arm of its own (plant, four agents, supervisor; every process with
//! `--stamp-transit`, so each summary times what reached it per key): setpoint to agent,
//! state to supervisor, sensor to agent, command to plant; then operator e-stops, each
//! timed from the request to every joint's applied torque at zero (the plant's truth),
//! each followed by a reset; then one agent killed, timed to the supervisor's protective
//! stop and to every other joint reporting it. The pure parts (the figures, the
//! every-joint rule) are in [`rehabexos_tests::bench`].

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use protocol::status::agent::AgentSummary;
use protocol::status::plant::RunSummary;
use protocol::status::supervisor::SupervisorSummary;
use protocol::{
    Command as SafetyCommand, Faults, JointId, JointLeaf, JointState, JointTruth, OperatorAction,
    OperatorRequest, SupervisorCommand, SystemConfig,
};
use rehabexos_tests::bench::{
    DeploymentFigures, ESTOP_TIMEOUT_MS, KILL_TIMEOUT_MS, TrialFigures, every_joint_by,
};
use zenoh::Wait;
use zenoh_driver::session::{Role, ZenohArgs, ask_json};

use crate::bench_cmd::{BenchArgs, Link, child_command, last_document, log_transports};
use crate::launch_cmd::{Running, spawn, terminate, wait_all};

/// The deployment run's own key prefix.
const PREFIX: &str = "rehabexos-bench-deploy";
/// The arm's joints, the last one killed.
const JOINTS: [&str; 4] = ["J1", "J2", "J3", "J4"];
/// The longest the system may take to come up (every joint's truth seen).
const START_UP: Duration = Duration::from_secs(90);
/// Torque on every joint for this long before the first trial (the start-up ramp).
const SETTLE: Duration = Duration::from_secs(3);
/// Pauses between the steps of a trial.
const AFTER_ESTOP: Duration = Duration::from_millis(200);
const AFTER_RESET_MAX: Duration = Duration::from_secs(5);
const AFTER_RESET: Duration = Duration::from_millis(700);
/// The operator's query's own bound.
const ASK_TIMEOUT: Duration = Duration::from_secs(2);

/// What the bench's observer session heard, stamped on arrival (ns since `start`).
#[derive(Default)]
struct Heard {
    /// Applied motor torque is zero.
    torque_off: Vec<(u64, JointId, bool)>,
    /// The joint's state has the protective stop latched.
    stopped: Vec<(u64, JointId, bool)>,
    /// Protective-stop commands of the supervisor.
    stop_commands: Vec<u64>,
    /// The killed agent's liveliness token going.
    token_gone: Vec<u64>,
}

fn since(start: Instant) -> u64 {
    u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

fn ms_between(from_ns: u64, to_ns: u64) -> f64 {
    to_ns.saturating_sub(from_ns) as f64 / 1e6
}

/// Waits until `done` says so over what was heard, at most `within`.
fn wait_until(
    heard: &Mutex<Heard>,
    within: Duration,
    done: impl Fn(&Heard) -> Option<u64>,
) -> Option<u64> {
    let until = Instant::now() + within;
    loop {
        if let Some(at) = heard.lock().ok().and_then(|h| done(&h)) {
            return Some(at);
        }
        if Instant::now() >= until {
            return None;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn operator(session: &zenoh::Session, key: &str, action: OperatorAction) -> anyhow::Result<()> {
    let request = OperatorRequest {
        seq: 1,
        timestamp_ns: 0,
        action,
    };
    let bytes = protocol::encode(&request).context("encoding the operator request")?;
    ask_json(
        session,
        key,
        Some(&bytes),
        ASK_TIMEOUT,
        ASK_TIMEOUT,
        "supervisor",
    )
    .with_context(|| format!("the operator's {action:?}"))?;
    Ok(())
}

/// The summary document `T` a process printed last.
fn summary_of<T: serde::de::DeserializeOwned>(p: &Running) -> Option<T> {
    let text = p.stdout.lock().map(|s| s.clone()).unwrap_or_default();
    last_document(&text)
}

/// Runs the deployment run and returns its figures.
pub(crate) fn deployment_run(
    args: &BenchArgs,
    env: &[(String, String)],
    period: Duration,
    estops: usize,
    bins: (&Path, &Path, &Path),
) -> anyhow::Result<DeploymentFigures> {
    let (plant_bin, agent_bin, supervisor_bin) = bins;
    let quiet = !args.verbose;
    let period_arg = period.as_secs_f64().to_string();
    let dir = std::env::temp_dir().join(format!("exo-lab-deploy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let hub = args.link.endpoint(&dir, "hub")?;
    // Long enough for every trial; the run is ended by terminating it.
    let trial_s = (AFTER_ESTOP + AFTER_RESET_MAX + AFTER_RESET).as_secs_f64() + 1.0;
    let duration_s = START_UP.as_secs_f64() + 30.0 + estops as f64 * trial_s;
    let rt_args = args.realtime.child_args();
    let common = |cmd: &mut std::process::Command, name: &str| -> anyhow::Result<()> {
        cmd.args(["--prefix", PREFIX, "--stamp-transit"]);
        if args.zenoh_lowlatency {
            cmd.arg("--zenoh-lowlatency");
        }
        if args.link != Link::Tcp && name != "sim-plant" {
            cmd.args(["-l", &args.link.endpoint(&dir, name)?]);
        }
        cmd.args(&rt_args);
        log_transports(cmd, env);
        Ok(())
    };
    let mut procs: Vec<Running> = Vec::new();
    let result = (|| -> anyhow::Result<DeploymentFigures> {
        let mut plant = child_command(plant_bin, args.plant_cpus.as_deref(), env);
        plant.args(["run", "--scenario", "arm-hold", "--timing", "realtime"]);
        plant.args(["--summary", "--period", &period_arg]);
        plant.args(["--duration", &duration_s.to_string(), "-l", &hub]);
        common(&mut plant, "sim-plant")?;
        plant.args(&args.plant_arg);
        procs.push(spawn("sim-plant", plant, quiet)?);
        let mut supervisor = child_command(supervisor_bin, args.agent_cpus.as_deref(), env);
        supervisor.args(["run", "--timing", "realtime", "--summary"]);
        supervisor.args(["--plant-period", &period_arg]);
        supervisor.args(["--duration", &(duration_s + 10.0).to_string(), "-e", &hub]);
        common(&mut supervisor, "supervisor")?;
        procs.push(spawn("supervisor", supervisor, quiet)?);
        let config = SystemConfig::embedded()?;
        for joint in JOINTS {
            let mut agent = child_command(agent_bin, args.agent_cpus.as_deref(), env);
            agent.args(["run", "--joint", joint, "--timing", "realtime", "--summary"]);
            agent.args(["--period", &period_arg, "-e", &hub]);
            agent.args(["--duration", &(duration_s + 10.0).to_string()]);
            if config
                .joint_actuator(joint)
                .is_ok_and(|a| a.friction.is_some())
            {
                agent.arg("--friction-model");
            }
            common(&mut agent, joint)?;
            agent.args(&args.agent_arg);
            procs.push(spawn(joint, agent, quiet)?);
        }
        eprintln!(
            "[bench] deployment: the supervised arm with transit stamps, {estops} e-stops, then {} killed (hub {hub})...",
            JOINTS[3]
        );

        let zargs = ZenohArgs {
            connect: vec![hub.clone()],
            prefix: PREFIX.to_owned(),
            lowlatency: args.zenoh_lowlatency,
            ..ZenohArgs::default()
        };
        let keys = zargs.keys()?;
        let session = zargs
            .open(Role::Member)
            .context("opening the deployment run's observer session")?;
        let start = Instant::now();
        let heard = Arc::new(Mutex::new(Heard::default()));
        let truths = {
            let heard = Arc::clone(&heard);
            session
                .declare_subscriber(keys.plant_truth_all())
                .callback(move |sample| {
                    let at = since(start);
                    if let Ok(truth) = protocol::decode::<JointTruth>(&sample.payload().to_bytes())
                        && let Ok(mut h) = heard.lock()
                    {
                        h.torque_off.push((at, truth.joint, truth.tau_m_nm == 0.0));
                    }
                })
                .wait()
                .map_err(|e| anyhow!("subscribing to the plant's truth: {e}"))?
        };
        let states = {
            let heard = Arc::clone(&heard);
            session
                .declare_subscriber(keys.every_joint(JointLeaf::State))
                .callback(move |sample| {
                    let at = since(start);
                    if let Ok(state) = protocol::decode::<JointState>(&sample.payload().to_bytes())
                        && let Ok(mut h) = heard.lock()
                    {
                        let stopped = state.faults_latched.contains(Faults::PROTECTIVE_STOP);
                        h.stopped.push((at, state.joint, stopped));
                    }
                })
                .wait()
                .map_err(|e| anyhow!("subscribing to the joint states: {e}"))?
        };
        let commands = {
            let heard = Arc::clone(&heard);
            session
                .declare_subscriber(keys.supervisor_command())
                .callback(move |sample| {
                    let at = since(start);
                    if let Ok(command) =
                        protocol::decode::<SupervisorCommand>(&sample.payload().to_bytes())
                        && command.command == SafetyCommand::ProtectiveStop
                        && let Ok(mut h) = heard.lock()
                    {
                        h.stop_commands.push(at);
                    }
                })
                .wait()
                .map_err(|e| anyhow!("subscribing to the supervisor's commands: {e}"))?
        };
        let victim_id: JointId = JOINTS[3].parse()?;
        let tokens = {
            let heard = Arc::clone(&heard);
            session
                .liveliness()
                .declare_subscriber(keys.alive_agent(victim_id))
                .callback(move |sample| {
                    let at = since(start);
                    if sample.kind() == zenoh::sample::SampleKind::Delete
                        && let Ok(mut h) = heard.lock()
                    {
                        h.token_gone.push(at);
                    }
                })
                .wait()
                .map_err(|e| anyhow!("subscribing to {}'s token: {e}", JOINTS[3]))?
        };
        let joints: Vec<JointId> = JOINTS
            .iter()
            .map(|j| j.parse::<JointId>())
            .collect::<Result<_, _>>()?;
        let torque_on = |h: &Heard, from_ns: u64| {
            let on: Vec<(u64, JointId, bool)> = h
                .torque_off
                .iter()
                .map(|&(at, j, off)| (at, j, !off))
                .collect();
            every_joint_by(&joints, &on, from_ns)
        };
        if wait_until(&heard, START_UP, |h| torque_on(h, 0)).is_none() {
            bail!("the arm did not come up: no torque on every joint within {START_UP:?}");
        }
        std::thread::sleep(SETTLE);
        let operator_key = keys.supervisor_operator();
        let mut estop_ms = Vec::with_capacity(estops);
        for _ in 0..estops {
            let from = since(start);
            operator(&session, &operator_key, OperatorAction::EStop)?;
            let off = wait_until(&heard, Duration::from_millis(ESTOP_TIMEOUT_MS), |h| {
                every_joint_by(&joints, &h.torque_off, from)
            });
            estop_ms.push(off.map(|at| ms_between(from, at)));
            std::thread::sleep(AFTER_ESTOP);
            let reset_at = since(start);
            operator(&session, &operator_key, OperatorAction::Reset)?;
            if wait_until(&heard, AFTER_RESET_MAX, |h| torque_on(h, reset_at)).is_none() {
                bail!(
                    "after a reset the torque did not come back on every joint within {AFTER_RESET_MAX:?}"
                );
            }
            std::thread::sleep(AFTER_RESET);
        }

        // One agent killed: the others must be stopped.
        let victim = procs
            .iter_mut()
            .find(|p| p.name == JOINTS[3])
            .ok_or_else(|| anyhow!("no agent {} to kill", JOINTS[3]))?;
        let killed_at = since(start);
        victim.child.kill().context("killing the agent")?;
        let within = Duration::from_millis(KILL_TIMEOUT_MS);
        let token_at = wait_until(&heard, within, |h| {
            h.token_gone
                .iter()
                .copied()
                .filter(|&at| at >= killed_at)
                .min()
        });
        let command_at = wait_until(&heard, within, |h| {
            h.stop_commands
                .iter()
                .copied()
                .filter(|&at| at >= killed_at)
                .min()
        });
        let others = &joints[..3];
        let stopped_at = wait_until(&heard, within, |h| {
            every_joint_by(others, &h.stopped, killed_at)
        });
        drop((truths, states, commands, tokens));
        let _ = session.close().wait();

        for p in procs.iter_mut() {
            terminate(p);
        }
        wait_all(&mut procs, Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(200));
        let mut setpoint_to_agent_us = BTreeMap::new();
        let mut sensor_to_agent_us = BTreeMap::new();
        let mut state_to_supervisor_us = None;
        let mut command_to_plant_us = None;
        for p in &procs {
            match p.name.as_str() {
                "sim-plant" => {
                    if let Some(s) = summary_of::<RunSummary>(p) {
                        command_to_plant_us = s
                            .transit_us
                            .iter()
                            .find(|(k, _)| k.ends_with("/command"))
                            .map(|(_, v)| *v);
                    }
                }
                "supervisor" => {
                    if let Some(s) = summary_of::<SupervisorSummary>(p) {
                        state_to_supervisor_us = s.transit_us.values().next().copied();
                    }
                }
                joint => {
                    if let Some(s) = summary_of::<AgentSummary>(p) {
                        for (key, figures) in s.transit_us {
                            if key.ends_with("/setpoint") {
                                setpoint_to_agent_us.insert(joint.to_owned(), figures);
                            } else if key.ends_with("/sensor") {
                                sensor_to_agent_us.insert(joint.to_owned(), figures);
                            }
                        }
                    }
                }
            }
        }
        let period_ms = period.as_secs_f64() * 1e3;
        let kill_to_joints_stopped_ms = stopped_at.map(|at| ms_between(killed_at, at));
        Ok(DeploymentFigures {
            period_ms,
            setpoint_to_agent_us,
            state_to_supervisor_us,
            sensor_to_agent_us,
            command_to_plant_us,
            estop_ms: TrialFigures::of(&estop_ms),
            estop_to_torque_off_ms: estop_ms,
            kill_to_token_gone_ms: token_at.map(|at| ms_between(killed_at, at)),
            kill_to_stop_command_ms: command_at.map(|at| ms_between(killed_at, at)),
            kill_to_joints_stopped_ms,
            kill_to_joints_stopped_periods: kill_to_joints_stopped_ms.map(|ms| ms / period_ms),
            killed: JOINTS[3].to_owned(),
        })
    })();
    for p in procs.iter_mut() {
        let _ = p.child.kill();
    }
    wait_all(&mut procs, Duration::from_secs(5));
    let _ = std::fs::remove_dir_all(&dir);
    result
}
