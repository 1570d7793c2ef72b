//! Live tuning as real processes: sim-plant (the paper's Fig. 8 rig) and one joint-agent
//! in lockstep over Zenoh on a free loopback port. Mid-run the operator's
//! `joint-agent tune` retunes q1; the answer, the agent's info queryable and the plant's
//! trace must agree that the new gains are in force from a known tick on, that the motor
//! torque did not jump at the swap (the run equals the same run without the retune, in
//! memory, up to the swap, and its first command after it is the old law's), and that
//! refused requests (a q1 that breaks the delay-margin rule, a q2 of zero) leave the
//! gains in force with the reason.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use joint_agent::Law;
use protocol::status::agent::{AgentInfo, TuneReply};
use protocol::status::plant::RunSummary;
use protocol::{Faults, SystemConfig};
use rehabexos_tests::procs::{Proc, binary, free_port};
use rehabexos_tests::study::{RunSpec, run};
use rehabexos_tests::system::{agent_summary, finish, open_member_session, read_trace, typed};
use zenoh::Wait;

/// The agent's info, asked from the test process (one Zenoh session, reused): `None`
/// when no answer came; an answer that is not an [`AgentInfo`] fails the test.
fn info(session: &zenoh::Session, key: &str) -> Option<AgentInfo> {
    let replies = session
        .get(key)
        .timeout(Duration::from_millis(1000))
        .wait()
        .ok()?;
    let reply = replies.recv().ok()?;
    let sample = reply.result().ok()?;
    let text = sample.payload().try_to_string().ok()?;
    Some(
        serde_json::from_str(&text).unwrap_or_else(|e| {
            panic!("the agent's info does not read as an AgentInfo: {e}\n{text}")
        }),
    )
}

/// `joint-agent tune ...`: (exit success, the answer, stderr).
fn tune(hub: &str, prefix: &str, args: &[&str]) -> (bool, Option<TuneReply>, String) {
    let out = Command::new(binary("joint-agent"))
        .args(["tune", "--joint", "J1", "--timeout-ms", "20000"])
        .args(args)
        .args(["-e", hub, "--prefix", prefix])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let answer = stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok());
    (
        out.status.success(),
        answer,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn retune_mid_run_is_bumpless_and_a_refused_one_changes_nothing() {
    // Long enough in plant time for three operator commands (each a process that opens a
    // Zenoh session) while the lockstep plant races on.
    let duration_s = 40.0;
    let ticks = 40_000u64;
    let dir = std::env::temp_dir().join(format!("rehabexos-tune-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("plant.csv");
    let port = free_port();
    let hub = format!("tcp/127.0.0.1:{port}");
    let prefix = format!("rxtune{port}");
    let config = SystemConfig::embedded().unwrap();
    let ag1 = config.actuator("ag1").unwrap();
    let max_step_nm = ag1.motor_torque_rate_max_nm_per_s * 1e-3;

    let mut plant = Command::new(binary("sim-plant"));
    plant
        .args(["run", "--scenario", "fig8", "--timing", "lockstep"])
        .args(["--duration", &duration_s.to_string(), "--summary"])
        .args(["-l", &hub, "--prefix", &prefix])
        .args(["--lockstep-timeout-ms", "5000"])
        .arg("--trace-csv")
        .arg(&csv);
    let plant = Proc::spawn("sim-plant", plant);
    let mut agent = Command::new(binary("joint-agent"));
    agent
        .args(["run", "--joint", "J1", "--timing", "lockstep"])
        .args(["--setpoint", "paper", "--friction-model", "--law", "jtf1"])
        .args(["--jl", &ag1.jl_kg_m2.to_string()])
        .args(["-e", &hub, "--prefix", &prefix, "--summary"])
        .args(["--max-samples", &ticks.to_string()]);
    let agent = Proc::spawn("joint-agent", agent);

    let (keys, session) = open_member_session(&hub, &prefix).unwrap();
    let info_key = keys.info("J1".parse().unwrap());
    // Running, and past the start-up (tick 1000).
    let give_up = Instant::now() + Duration::from_secs(120);
    let before = loop {
        if let Some(i) = info(&session, &info_key)
            && i.status.status == "running"
            && i.status.sensor_tick > 1000
        {
            break i;
        }
        assert!(Instant::now() < give_up, "the agent never got going");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(before.tuning.q1, 500.0, "{:?}", before.tuning);
    assert_eq!(before.tuning.retuned_count, 0);

    // Accepted: a stiffer q1.
    let (ok, answer, err) = tune(&hub, &prefix, &["--q1", "2000"]);
    assert!(ok, "{answer:?} {err}");
    let answer = answer.unwrap_or_else(|| panic!("no answer to the retune: {err}"));
    assert!(answer.accepted, "{answer:?}");
    assert_eq!(answer.tuning.q1, 2000.0, "{answer:?}");
    assert_eq!(answer.tuning.retuned_count, 1, "{answer:?}");
    let swap_tick = answer.tuning.retuned_after_tick.unwrap();
    // `gains_in_force` stays a JSON value in the documents (its shape is the design
    // code's), so it is compared as one.
    let gains = answer.gains_in_force.clone();
    assert_ne!(gains, before.gains_in_force);
    eprintln!(
        "accepted: q1 2000 in force after tick {swap_tick}, designed in {:.0} us, gains {gains}",
        answer.design_us.unwrap_or(f64::NAN),
    );
    // The info queryable shows the gains in force.
    let after = info(&session, &info_key).unwrap();
    assert_eq!(after.gains_in_force, gains);
    assert_eq!(after.tuning.q1, 2000.0);

    // Refused: an observer so fast the loop keeps no period of delay margin (with q1
    // 2000 already against the free link; with the paper's q1 against the clamped one);
    // one so slow the clamped loop is unstable without delay; and a zero q2 (the client
    // refuses it before sending, naming it).
    let (ok, answer, err) = tune(&hub, &prefix, &["--v-over-w", "1e9"]);
    assert!(!ok, "{answer:?}");
    let answer = answer.unwrap_or_else(|| panic!("no answer to the retune: {err}"));
    assert!(!answer.accepted, "{answer:?} {err}");
    let reason = answer.reason.as_deref().unwrap();
    assert!(reason.contains("delay margin against the"), "{reason}");
    assert!(err.contains(reason), "{err}");
    assert_eq!(answer.gains_in_force, gains, "{answer:?}");
    eprintln!("refused: V/W 1e9: {reason}");
    let (ok, answer, err) = tune(&hub, &prefix, &["--v-over-w", "1e4"]);
    assert!(!ok, "{answer:?}");
    let answer = answer.unwrap_or_else(|| panic!("no answer to the retune: {err}"));
    let reason = answer.reason.as_deref().unwrap_or_default();
    assert!(reason.contains("unstable"), "{answer:?} {err}");
    assert_eq!(answer.gains_in_force, gains, "{answer:?}");
    eprintln!("refused: V/W 1e4: {reason}");
    let (ok, _, err) = tune(&hub, &prefix, &["--q2", "0"]);
    assert!(!ok && err.contains("q2"), "{err}");
    let last = info(&session, &info_key).unwrap();
    assert_eq!(last.gains_in_force, gains);
    assert_eq!(last.tuning.q1, 2000.0);
    assert_eq!(last.tuning.retuned_count, 1);
    let still_running = last.status.sensor_tick < ticks - 1;
    let _ = session.close().wait();

    let (plant_summary, plant_err) = finish(plant, Duration::from_secs(300));
    let (agent_line, _) = finish(agent, Duration::from_secs(30));
    let plant_run: RunSummary = typed("the plant's summary", &plant_summary);
    assert_eq!(plant_run.ticks, ticks, "{plant_summary} {plant_err}");
    let agent = agent_summary(&agent_line);
    assert_eq!(agent.core.faults_latched, Faults::NONE, "{agent_line}");
    assert!(still_running, "the run ended before the requests were done");

    // The trace against the same run without the retune, in memory (the distributed
    // lockstep loop equals it bit for bit, `distributed.rs`): identical up to the swap;
    // the first command after it is the old law's own next one on the same estimate
    // (bumpless: whatever step the old law would have made, no more); from there the
    // new law is in force.
    // The new regulator answered sample swap_tick + 1 first; the plant holds each
    // command from its tick on.
    let mut spec = RunSpec::new("fig8", Law::Jtf1);
    spec.friction_model = Some(true);
    spec.setpoint = Some(String::from("paper"));
    spec.duration_s = Some(duration_s);
    let reference: Vec<f64> = run(&spec, &config)
        .unwrap()
        .trace
        .iter()
        .map(|r| r.tau_m_nm)
        .collect();
    let rows = read_trace(&csv).unwrap();
    let tau: Vec<f64> = rows.iter().map(|r| r.tau_m_cmd_nm).collect();
    assert_eq!(tau.len(), reference.len());
    let s = usize::try_from(swap_tick).unwrap() + 1;
    for i in 0..s {
        assert_eq!(
            tau[i].to_bits(),
            reference[i].to_bits(),
            "tick {i}, before the swap: tau_m {} vs {} without the retune",
            tau[i],
            reference[i]
        );
    }
    let step_at_swap = (tau[s] - tau[s - 1]).abs();
    let old_law_step = (reference[s] - reference[s - 1]).abs();
    let departed = (s + 1..s + 300).find(|&i| (tau[i] - reference[i]).abs() > 1e-6);
    let largest_old_law_step = reference[1000..]
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    let largest_transfer = tau[s..s + 300]
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "tau_m step at the swap (tick {s}): {step_at_swap:.4} Nm, the old law's own step there \
         {old_law_step:.4} Nm; the new law departs at tick {departed:?}; largest step over the \
         0.3 s after {largest_transfer:.4} Nm, of the old law over the run \
         {largest_old_law_step:.4} Nm; rate limit {max_step_nm} Nm per tick"
    );
    assert!(
        (tau[s] - reference[s]).abs() < 1e-9,
        "the first command after the swap {} is not the old law's {}",
        tau[s],
        reference[s]
    );
    assert!(departed.is_some(), "the new law never took over");
    std::fs::remove_dir_all(&dir).ok();
}
