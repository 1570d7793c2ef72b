//! The black box, in process: pinned bytes of the file format, round trips, rejections,
//! and record == replay after real fault paths (stale setpoint, NaN sample, e-stop and
//! reset, a retune inside the window, a window that has wrapped the ring).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::blackbox::format::{
    self, BlackBoxFile, CHECKPOINT_SIZE, FormatError, Identity, RECORD_SIZE, ReplayParams,
};
use joint_agent::blackbox::{
    Dump, DumpReason, Event, FLAG_FALLBACK_LAW, FLAG_INERTIA_PRESENT, Kind, Record, Recorder,
    replay, show,
};
use joint_agent::retune::{TuneChange, design_candidate};
use joint_agent::{AgentCore, AgentParams, LawInForce, SetpointSource};
use proptest::prelude::*;
use protocol::Pacing;
use protocol::{Command, Faults, JointId, SensorSample, Setpoint, SupervisorCommand, SystemConfig};

const MS: u64 = 1_000_000;

fn j1() -> JointId {
    "J1".parse().unwrap()
}

fn params() -> AgentParams {
    let mut p = AgentParams::new(j1());
    p.timing = Pacing::Lockstep;
    p.setpoint = SetpointSource::Supervisor;
    p
}

fn actuator() -> protocol::ActuatorConfig {
    SystemConfig::embedded()
        .unwrap()
        .joint_actuator("J1")
        .unwrap()
        .clone()
}

fn identity(p: &AgentParams, capacity: usize) -> Identity {
    Identity {
        joint: p.joint,
        agent_version: "test".into(),
        actuator: actuator(),
        params: ReplayParams::of(p),
        capacity_records: capacity as u64,
        trigger_faults: Vec::new(),
    }
}

fn sample(tick: u64) -> SensorSample {
    let t = tick as f64 * 1e-3;
    SensorSample {
        joint: j1(),
        seq: tick + 1,
        timestamp_ns: tick * MS + 17,
        tick,
        tau_s_nm: 8.0 * (2.0 * t).sin() + 0.3 * (37.0 * t).sin(),
        theta_m_rad: 0.2 * t.sin(),
        theta_m_dot_rad_per_s: 0.2 * t.cos(),
        theta_l_rad: 0.19 * t.sin(),
    }
}

fn setpoint(seq: u64, tick: u64) -> Setpoint {
    let t = tick as f64 * 1e-3;
    Setpoint {
        joint: j1(),
        seq,
        timestamp_ns: tick * MS,
        tau_l_d_nm: 5.0 * (1.3 * t).sin(),
        tau_g_nm: 2.0,
        tau_s_d_dot_nm_per_s: seq.is_multiple_of(2).then_some(1.25),
        // Sweeps 0.4..1.8 kg m^2 every 3 s (a scheduling agent switches on it); every
        // 5th setpoint carries none.
        link_inertia_kg_m2: (!seq.is_multiple_of(5))
            .then(|| 0.4 * (1.8_f64 / 0.4).powf((t * std::f64::consts::PI / 3.0).sin().abs())),
    }
}

/// An agent and its recorder driven the way `joint-agent run` drives them.
struct Rig {
    core: AgentCore,
    recorder: Recorder,
    /// Every dump written, decoded from its bytes (the buffer goes back, as the writer
    /// thread does).
    dumps: Vec<(DumpReason, BlackBoxFile)>,
    command_seq: u64,
}

impl Rig {
    fn new(capacity: usize) -> Rig {
        Self::with_params(capacity, params())
    }

    fn with_params(capacity: usize, params: AgentParams) -> Rig {
        Rig {
            core: AgentCore::new(&actuator(), params).unwrap(),
            recorder: Recorder::with_capacity(capacity, 8),
            dumps: Vec::new(),
            command_seq: 0,
        }
    }

    fn handle(&mut self, event: Event, now: u64) {
        let (accepted, answered) = match event {
            Event::Retune(_) => unreachable!("use retune()"),
            _ => replay::apply(&mut self.core, &event, now),
        };
        self.recorder
            .record(&self.core, now, event, accepted, answered);
    }

    fn poll(&mut self) {
        if let Some(d) = self.recorder.poll() {
            let file = self.file(&d);
            let reason = d.reason;
            self.recorder.give_back(d.into_buffer());
            self.dumps.push((reason, file));
        }
    }

    /// One plant tick: setpoints every 4 ticks (while `supervisor`), the sample, a tick.
    fn tick(&mut self, tick: u64, supervisor: bool) {
        self.tick_seen(tick, supervisor, true);
    }

    /// One plant tick whose sample reaches the agent only if `seen`.
    fn tick_seen(&mut self, tick: u64, supervisor: bool, seen: bool) {
        self.poll();
        let now = tick * MS + 250;
        if supervisor && tick.is_multiple_of(4) {
            self.handle(Event::Setpoint(setpoint(tick / 4 + 1, tick)), now);
        }
        if seen {
            self.handle(Event::Sensor(sample(tick)), now + 10);
        }
        self.handle(Event::Tick, now + 20);
    }

    fn command(&mut self, command: Command, now: u64) {
        self.command_seq += 1;
        let c = SupervisorCommand {
            joint: None,
            seq: self.command_seq,
            timestamp_ns: now,
            command,
        };
        self.handle(Event::Command(c), now);
    }

    fn retune(&mut self, q1: f64, now: u64) {
        let change = TuneChange {
            q1: Some(q1),
            ..TuneChange::default()
        };
        let c = design_candidate(
            self.core.design_inputs(),
            &change,
            &self.core.params().tune_rules(),
            self.core.fallback_q1(),
        )
        .unwrap();
        self.core.install(c);
        let tuning = self.core.design_inputs().tuning;
        self.recorder
            .record(&self.core, now, Event::Retune(tuning), true, false);
    }

    /// Polls until the dump in progress is out.
    fn drain(&mut self) {
        for _ in 0..1000 {
            if !self.recorder.busy() {
                return;
            }
            self.poll();
        }
        panic!("the dump never finished");
    }

    fn file(&self, dump: &Dump) -> BlackBoxFile {
        let bytes = format::encode_dump(
            dump,
            &identity(self.core.params(), self.recorder.capacity()),
            1_765_000_000_000_000_000,
        )
        .unwrap();
        format::decode(&bytes).unwrap()
    }
}

fn assert_replays(file: &BlackBoxFile) -> replay::ReplayReport {
    let report = replay::replay(file).unwrap();
    assert!(report.identical(), "{:?}", report.divergence);
    assert!(report.records_replayed > 0);
    report
}

#[test]
fn a_stale_setpoint_dumps_once_and_replays_bit_for_bit() {
    let mut rig = Rig::new(8000);
    for tick in 0..3000 {
        rig.tick(tick, true);
    }
    // The supervisor goes quiet: stale setpoint, protective stop, torque off 2 s later.
    for tick in 3000..5600 {
        rig.tick(tick, false);
    }
    rig.drain();
    assert_eq!(rig.dumps.len(), 1, "one dump per episode");
    let (reason, file) = &rig.dumps[0];
    assert!(matches!(reason, DumpReason::Fault(f) if f.contains(Faults::STALE_SETPOINT)));
    assert_eq!(
        file.identity.trigger_faults,
        Vec::<String>::new(),
        "set by the writer thread"
    );
    let report = assert_replays(file);
    eprintln!(
        "stale setpoint: {} records in the file, replayed {} from checkpoint {}, ticks {:?}",
        file.records.len(),
        report.records_replayed,
        report.started_at_index,
        report.ticks
    );
    // The window reaches back before the trigger and covers it.
    let trigger = file
        .records
        .iter()
        .find(|r| r.index == file.trigger_index)
        .unwrap();
    assert!(Faults::from_bits_retain(trigger.faults_latched).contains(Faults::STALE_SETPOINT));
    assert!(report.started_at_index < file.trigger_index);
    // Idle ticks that changed nothing were not recorded.
    assert!(rig.recorder.counters().ticks_skipped > 1000);
}

/// The setpoint shaping's state (the link-acceleration filter, the handle sensor's last
/// sample) is in the checkpoints and the handle samples are records: an agent on the
/// acceleration law and one on the interaction loop, whose handle sensor goes quiet
/// (the unlatched fallback) and then the supervisor too (a fault dump), replay exactly.
#[test]
fn shaped_setpoints_replay_bit_for_bit() {
    use joint_agent::shaping::Shaping;
    for shaping in [
        Shaping::Acceleration { jl_kg_m2: 0.07 },
        Shaping::InteractionLoop { k_tau_l: 2.0 },
    ] {
        let mut p = params();
        p.shaping = shaping;
        let mut rig = Rig::with_params(3000, p);
        for tick in 0..5000u64 {
            let supervisor = tick < 4000;
            if shaping.needs_interaction_sensor() && !(2000..2100).contains(&tick) {
                let t = tick as f64 * 1e-3;
                let interaction = protocol::InteractionSample {
                    joint: j1(),
                    seq: tick + 1,
                    timestamp_ns: tick * MS + 5,
                    tick,
                    tau_l_nm: 1.5 * (3.0 * t).sin(),
                };
                rig.handle(Event::Interaction(interaction), tick * MS + 200);
            }
            rig.tick(tick, supervisor);
        }
        rig.drain();
        assert_eq!(
            rig.dumps.len(),
            1,
            "{}: one stale-setpoint dump",
            shaping.name()
        );
        let file = &rig.dumps[0].1;
        assert_eq!(file.identity.params.shaping, shaping);
        let report = assert_replays(file);
        if shaping.needs_interaction_sensor() {
            assert!(file.records.iter().any(|r| r.kind == Kind::Interaction));
            assert_eq!(
                rig.core.fault_count(Faults::STALE_INTERACTION_SENSOR),
                1,
                "the gap raised it once"
            );
        }
        eprintln!(
            "{}: {} records replayed bit for bit",
            shaping.name(),
            report.records_replayed
        );
    }
}

#[test]
fn a_nan_sample_an_e_stop_a_reset_and_a_retune_replay_bit_for_bit() {
    let mut rig = Rig::new(6000);
    for tick in 0..1200 {
        rig.tick(tick, true);
    }
    rig.retune(2000.0, 1200 * MS);
    for tick in 1200..1800 {
        rig.tick(tick, true);
    }
    // A NaN sample: torque off, latched.
    let mut bad = sample(1800);
    bad.tau_s_nm = f64::NAN;
    rig.handle(Event::Sensor(bad), 1800 * MS + 5);
    for tick in 1801..2000 {
        rig.tick(tick, true);
    }
    rig.command(Command::Reset, 2000 * MS);
    for tick in 2000..2300 {
        rig.tick(tick, true);
    }
    rig.command(Command::EStop, 2300 * MS);
    rig.handle(Event::SensorNotFinite, 2300 * MS + 7);
    for tick in 2301..2500 {
        rig.tick(tick, true);
    }
    rig.drain();
    // Two episodes: the NaN (reset cleared it), then the e-stop.
    assert_eq!(rig.dumps.len(), 2);
    for (_, file) in &rig.dumps {
        assert_replays(file);
    }
    // An operator request while running.
    rig.command(Command::Reset, 2500 * MS);
    for tick in 2500..2600 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let (reason, file) = rig.dumps.last().unwrap();
    assert_eq!(*reason, DumpReason::Request);
    // The retune is inside the window, after the first checkpoint: the replay designs it
    // again from the recorded tuning.
    let retune = file
        .records
        .iter()
        .find(|r| r.kind == Kind::Retune)
        .unwrap();
    assert!(file.checkpoints[0].before_index < retune.index);
    assert_eq!(file.checkpoints[0].snapshot.tuning.q1, 500.0);
    assert_replays(file);
    let csv = show::csv(file);
    assert_eq!(csv.lines().count(), file.records.len() + 1);
    assert!(csv.contains(",command,1,0,running,,reset,"), "a reset row");
    // The header as a tool reads it: its JSON text parses back into the same summary,
    // and it says what the file holds.
    let summary = show::header(file);
    let text = serde_json::to_string_pretty(&show::header_json(file)).unwrap();
    let read: show::FileSummary = serde_json::from_str(&text).unwrap();
    assert_eq!(read, summary);
    // So does everything (`--format json`).
    let all: show::FileView = serde_json::from_str(&show::json(file).to_string()).unwrap();
    // (Compared as JSON: the NaN sample reads back as NaN, which equals nothing.)
    assert_eq!(serde_json::to_value(&all).unwrap(), show::json(file));
    assert_eq!(all.records.len(), file.records.len());
    assert_eq!(read.reason, "request");
    assert_eq!(read.records, file.records.len() as u64);
    assert_eq!(read.first_index, Some(file.records[0].index));
    let sensor_ticks: Vec<u64> = file
        .records
        .iter()
        .filter(|r| r.kind == Kind::Sensor)
        .map(|r| r.tick)
        .collect();
    assert_eq!(read.sensor_samples, sensor_ticks.len() as u64);
    assert_eq!(
        (read.first_tick, read.last_tick),
        (sensor_ticks.first().copied(), sensor_ticks.last().copied())
    );
    assert_eq!(read.checkpoints_before_index.len(), file.checkpoints.len());
}

/// The late-sample fallback's state is in the checkpoints and its law in the records'
/// flags: a window that contains the switch to the fallback law and one that starts
/// on it and contains the switch back replay exactly.
#[test]
fn the_fallback_law_and_its_switches_replay_bit_for_bit() {
    let mut rig = Rig::new(1000);
    // Bunched from tick 1000 to 1800: two samples seen, two lost.
    let lossy = |tick: u64| !(1000..1800).contains(&tick) || tick % 4 < 2;
    let run = |rig: &mut Rig, ticks: std::ops::Range<u64>| {
        for tick in ticks {
            rig.tick_seen(tick, true, lossy(tick));
        }
        rig.recorder.request();
        rig.drain();
    };
    run(&mut rig, 0..1500);
    run(&mut rig, 1500..2600);
    assert_eq!(rig.core.law_in_force(), LawInForce::Nominal);
    assert_eq!(rig.core.fallback().unwrap().1.switches, 2);
    let fallback_records = |file: &BlackBoxFile| {
        file.records
            .iter()
            .filter(|r| r.flags & FLAG_FALLBACK_LAW != 0)
            .count()
    };
    let (entry, exit) = (&rig.dumps[0].1, &rig.dumps[1].1);
    assert_eq!(
        entry.checkpoints[0].snapshot.late_samples.law,
        LawInForce::Nominal
    );
    assert!(fallback_records(entry) > 100);
    assert!(entry.records.first().unwrap().flags & FLAG_FALLBACK_LAW == 0);
    let on_fallback = |c: &&joint_agent::blackbox::Checkpoint| {
        let late = &c.snapshot.late_samples;
        (late.law, late.switches) == (LawInForce::Fallback, 1)
    };
    let c = *exit.checkpoints.iter().find(on_fallback).unwrap();
    assert_eq!(
        format::decode_checkpoint(&format::encode_checkpoint(&c)).unwrap(),
        c
    );
    assert!(exit.records.last().unwrap().flags & FLAG_FALLBACK_LAW == 0);
    for file in [entry, exit] {
        let report = assert_replays(file);
        let start = file
            .checkpoints
            .iter()
            .find(|c| c.before_index == report.started_at_index)
            .unwrap();
        // The exit's window starts on the fallback law.
        assert_eq!(
            start.snapshot.late_samples.law == LawInForce::Fallback,
            std::ptr::eq(file, exit)
        );
        eprintln!(
            "fallback: replayed {} records from checkpoint {}, ticks {:?}",
            report.records_replayed, report.started_at_index, report.ticks
        );
    }
    // An agent run without the fallback replays without it (the identity says so).
    let mut params = params();
    params.late_sample_fallback = false;
    let mut plain = Rig::with_params(1000, params);
    run(&mut plain, 0..1500);
    let file = &plain.dumps[0].1;
    assert!(!file.identity.params.late_sample_fallback);
    assert_eq!(fallback_records(file), 0);
    assert_replays(file);
}

#[test]
fn the_gain_schedule_and_its_switches_replay_bit_for_bit() {
    let mut params = params();
    params.gain_schedule = SystemConfig::embedded().unwrap().joints["J1"].gain_schedule;
    let mut rig = Rig::with_params(1500, params);
    for tick in 0..2000 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    for tick in 2000..4000 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let switches = rig.core.schedule().unwrap().state().switches;
    assert!(switches >= 4, "{switches} switches");
    for (_, file) in &rig.dumps {
        assert!(file.identity.params.gain_schedule.is_some());
        let inertia_records = file
            .records
            .iter()
            .filter(|r| r.flags & FLAG_INERTIA_PRESENT != 0)
            .count();
        assert!(inertia_records > 100, "{inertia_records}");
        // The window starts on an engaged point, after switches.
        let c = file.checkpoints[0];
        assert!(c.snapshot.schedule.engaged);
        assert_eq!(
            format::decode_checkpoint(&format::encode_checkpoint(&c)).unwrap(),
            c
        );
        let report = assert_replays(file);
        eprintln!(
            "gain schedule: replayed {} records from checkpoint {}, ticks {:?}",
            report.records_replayed, report.started_at_index, report.ticks
        );
    }
    let last = rig.dumps[1].1.checkpoints.last().unwrap().snapshot.schedule;
    let first = rig.dumps[1].1.checkpoints[0].snapshot.schedule;
    assert!(last.switches > first.switches, "{first:?} {last:?}");
}

#[test]
fn a_window_after_a_retune_starts_from_the_retuned_design() {
    let mut rig = Rig::new(1000);
    for tick in 0..100 {
        rig.tick(tick, true);
    }
    rig.retune(2000.0, 100 * MS);
    for tick in 100..3000 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let file = &rig.dumps[0].1;
    assert!(!file.records.iter().any(|r| r.kind == Kind::Retune));
    assert!(
        file.checkpoints
            .iter()
            .all(|c| c.snapshot.tuning.q1 == 2000.0)
    );
    assert_replays(file);
}

#[test]
fn a_corrupted_record_is_reported_as_the_first_divergence() {
    let mut rig = Rig::new(4000);
    for tick in 0..1500 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let mut file = rig.dumps[0].1.clone();
    let start = replay::replay(&file).unwrap().started_at_index;
    let victim = file
        .records
        .iter_mut()
        .find(|r| r.index > start + 100 && r.kind == Kind::Sensor)
        .unwrap();
    let index = victim.index;
    victim.tau_m_nm = f64::from_bits(victim.tau_m_nm.to_bits() ^ 1);
    let report = replay::replay(&file).unwrap();
    let d = report.divergence.unwrap();
    assert_eq!((d.index, d.field.as_str()), (index, "tau_m_nm"));
}

#[test]
fn the_ring_wraps_and_the_window_is_the_last_records() {
    let mut rig = Rig::new(1000);
    for tick in 0..5000 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let file = &rig.dumps[0].1;
    assert!(
        file.records.len() <= 1000 && file.records.len() > 800,
        "{}",
        file.records.len()
    );
    assert_eq!(
        file.records.last().unwrap().index + 1,
        rig.recorder.counters().records
    );
    assert_replays(file);
}

// ---------------------------------------------------------------------------------------
// The format

fn pinned_record() -> Record {
    Record {
        kind: Kind::Sensor,
        flags: 3,
        mode: 1,
        joint: 1,
        code: 0,
        index: 0x0102,
        now_ns: 1_000_000,
        seq: 7,
        timestamp_ns: 999_000,
        tick: 6,
        values: [1.5, -0.25, 0.0, 2.0],
        tau_m_nm: -3.0,
        command_seq: 7,
        x_hat: [1.0, 0.5, -1.0, 0.0],
        tau_l_d_nm: 4.0,
        tau_g_nm: -2.5,
        faults_active: Faults::MOTOR_TORQUE_LIMITED.bits(),
        faults_latched: 0,
    }
}

#[test]
fn a_record_has_pinned_bytes() {
    let bytes = format::encode_record(&pinned_record());
    assert_eq!(bytes.len(), RECORD_SIZE);
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    // A failing pin is a format change: bump format::VERSION and docs/blackbox.md.
    let expected = concat!(
        "01030101",
        "00000000",         // kind flags mode joint, code
        "0201000000000000", // index
        "40420f0000000000", // now_ns
        "0700000000000000", // seq
        "583e0f0000000000", // timestamp_ns
        "0600000000000000", // tick
        "000000000000f83f",
        "000000000000d0bf", // values
        "0000000000000000",
        "0000000000000040",
        "00000000000008c0", // tau_m_nm
        "0700000000000000", // command_seq
        "000000000000f03f",
        "000000000000e03f", // x_hat
        "000000000000f0bf",
        "0000000000000000",
        "0000000000001040", // tau_l_d_nm
        "00000000000004c0", // tau_g_nm
        "10000000",
        "00000000", // faults active, latched
    );
    assert_eq!(hex, expected);
    assert_eq!(format::decode_record(&bytes).unwrap(), pinned_record());
}

#[test]
fn the_header_has_pinned_bytes_and_the_sizes_are_the_documented_ones() {
    let p = params();
    let file = BlackBoxFile {
        joint: j1(),
        reason_code: 2,
        period_ns: 1_000_000,
        dumped_at_unix_ns: 0x0102_0304_0506_0708,
        trigger_index: 9,
        identity: identity(&p, 20000),
        checkpoints: Vec::new(),
        records: vec![pinned_record()],
    };
    let bytes = format::encode(&file).unwrap();
    let hex: String = bytes[..format::FIXED_HEADER_SIZE]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let expected = concat!(
        "5258424c4b424f58", // "RXBLKBOX"
        "0400",             // version 4
        "9800",             // record size 152
        "1603",             // checkpoint size 790
        "01",               // joint J1
        "02",               // reason: request
        "40420f0000000000", // period_ns
        "0807060504030201", // dumped_at_unix_ns
        "0900000000000000", // trigger_index
    );
    assert_eq!(&hex[..expected.len()], expected);
    let json_len = u32::from_le_bytes(bytes[40..44].try_into().unwrap()) as usize;
    assert_eq!(
        bytes.len(),
        44 + json_len + 4 + 4 + RECORD_SIZE,
        "header, identity, no checkpoint, one record"
    );
    assert_eq!(format::decode(&bytes).unwrap(), file);
    // A real checkpoint has the documented size.
    let mut rig = Rig::new(2000);
    for tick in 0..600 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let c = rig.dumps[0].1.checkpoints[0];
    assert_eq!(format::encode_checkpoint(&c).len(), CHECKPOINT_SIZE);
    assert_eq!(
        format::decode_checkpoint(&format::encode_checkpoint(&c)).unwrap(),
        c
    );
}

#[test]
fn bad_files_are_rejected_with_clear_errors() {
    let mut rig = Rig::new(2000);
    for tick in 0..700 {
        rig.tick(tick, true);
    }
    rig.recorder.request();
    rig.drain();
    let good = format::encode(&rig.dumps[0].1).unwrap();
    assert!(format::decode(&good).is_ok());

    let mut wrong_magic = good.clone();
    wrong_magic[0] = b'X';
    assert!(matches!(
        format::decode(&wrong_magic),
        Err(FormatError::BadMagic { .. })
    ));
    let mut wrong_version = good.clone();
    wrong_version[8] = 1;
    let e = format::decode(&wrong_version).unwrap_err();
    assert_eq!(e, FormatError::UnsupportedVersion { found: 1 });
    assert!(
        e.to_string()
            .contains("version 1 is not supported (this build reads version 4)"),
        "{e}"
    );
    // A checkpoint whose fallback law is neither nominal nor fallback.
    let c = rig.dumps[0].1.checkpoints[0];
    let mut bytes = format::encode_checkpoint(&c);
    bytes[CHECKPOINT_SIZE - 29 - 38] = 2;
    assert!(matches!(
        format::decode_checkpoint(&bytes),
        Err(FormatError::BadField {
            field: "late_samples_law",
            value: 2,
            ..
        })
    ));
    // Samples missed neither yes nor no (after the law, two means and the last gap).
    let mut bytes = format::encode_checkpoint(&c);
    bytes[CHECKPOINT_SIZE - 29 - 38 + 1 + 8 + 8 + 4] = 5;
    assert!(matches!(
        format::decode_checkpoint(&bytes),
        Err(FormatError::BadField {
            field: "late_samples_missed",
            value: 5,
            ..
        })
    ));
    // A gain schedule engaged neither yes nor no.
    let mut bytes = format::encode_checkpoint(&c);
    bytes[CHECKPOINT_SIZE - 29] = 7;
    assert!(matches!(
        format::decode_checkpoint(&bytes),
        Err(FormatError::BadField {
            field: "schedule_engaged",
            value: 7,
            ..
        })
    ));
    let mut trailing = good.clone();
    trailing.push(0);
    let e = format::decode(&trailing).unwrap_err();
    assert!(
        matches!(e, FormatError::TrailingBytes { count: 1, .. }),
        "{e}"
    );
    for cut in [3, 20, 60, good.len() - 700, good.len() - 1] {
        let e = format::decode(&good[..cut]).unwrap_err();
        assert!(
            matches!(
                e,
                FormatError::Truncated { .. } | FormatError::BadMagic { .. }
            ),
            "cut at {cut}: {e}"
        );
    }
    let e = format::decode(&good[..good.len() - 1]).unwrap_err();
    assert!(e.to_string().starts_with("truncated file: record"), "{e}");
    // A record with an unknown kind.
    let last = good.len() - RECORD_SIZE;
    let mut bad_kind = good.clone();
    bad_kind[last] = 99;
    assert!(matches!(
        format::decode(&bad_kind),
        Err(FormatError::BadField { field: "kind", .. })
    ));
}

fn arb_f64() -> impl Strategy<Value = f64> {
    prop_oneof![any::<f64>(), -1e3..1e3f64, Just(0.0), Just(-0.0)]
}

prop_compose! {
    fn arb_record()(
        kind in 1u8..=7, flags in 0u8..16, mode in 0u8..4, joint in 0u8..=32,
        command in 1u32..=3,
        ints in proptest::array::uniform6(any::<u64>()),
        values in proptest::array::uniform4(arb_f64()),
        x in proptest::array::uniform4(arb_f64()),
        outs in proptest::array::uniform3(arb_f64()),
        active in 0u32..(1 << 11), latched in 0u32..(1 << 11),
    ) -> Record {
        let kind = Kind::from_code(kind).unwrap();
        Record {
            kind, flags, mode, joint,
            code: if kind == Kind::Command { command } else { 0 },
            index: ints[0], now_ns: ints[1], seq: ints[2], timestamp_ns: ints[3],
            tick: ints[4], values, tau_m_nm: outs[0], command_seq: ints[5], x_hat: x,
            tau_l_d_nm: outs[1], tau_g_nm: outs[2],
            faults_active: active, faults_latched: latched,
        }
    }
}

fn same_bits(a: &Record, b: &Record) -> bool {
    format::encode_record(a) == format::encode_record(b)
}

proptest! {
    #[test]
    fn records_round_trip_bit_for_bit(r in arb_record()) {
        let bytes = format::encode_record(&r);
        prop_assert_eq!(bytes.len(), RECORD_SIZE);
        let back = format::decode_record(&bytes).unwrap();
        prop_assert!(same_bits(&r, &back));
        // A short or long record is refused.
        prop_assert!(format::decode_record(&bytes[..RECORD_SIZE - 1]).is_err());
    }

    #[test]
    fn files_round_trip(records in proptest::collection::vec(arb_record(), 0..20), first in 0u64..1_000_000) {
        let records: Vec<Record> = records
            .into_iter()
            .enumerate()
            .map(|(i, r)| Record { index: first + i as u64, ..r })
            .collect();
        let p = params();
        let file = BlackBoxFile {
            joint: j1(),
            reason_code: 1,
            period_ns: 1_000_000,
            dumped_at_unix_ns: first,
            trigger_index: first,
            identity: identity(&p, 100),
            checkpoints: Vec::new(),
            records,
        };
        let bytes = format::encode(&file).unwrap();
        let back = format::decode(&bytes).unwrap();
        prop_assert_eq!(back.records.len(), file.records.len());
        for (a, b) in file.records.iter().zip(&back.records) {
            prop_assert!(same_bits(a, b));
        }
        prop_assert_eq!(format::encode(&back).unwrap(), bytes);
    }
}
