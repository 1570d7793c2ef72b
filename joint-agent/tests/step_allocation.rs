//! The control step allocates nothing: `AgentCore::on_sensor` (one regulator step, the
//! safety rules, the timing histogram and the command) and `on_tick`, with the black-box
//! recorder on (every event recorded, checkpoints, a fault dump and an operator's dump
//! copied chunk by chunk and its buffer handed back), counted by a global allocator that
//! tallies allocations made on the test's own thread while it measures.

// A counting allocator needs `unsafe impl GlobalAlloc`; it only forwards to `System`.
#![allow(unsafe_code)]
#![allow(clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use joint_agent::blackbox::{Event, Recorder};
use joint_agent::{AgentCore, AgentParams, SetpointSource, setpoint::SetpointProfile};
use protocol::{JointId, SensorSample, Setpoint, SystemConfig};

struct Counting;

thread_local! {
    static MEASURING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // `try_with`: the allocator may run while thread-locals are being torn down.
    let _ = MEASURING.try_with(|m| {
        if m.get() {
            let _ = ALLOCATIONS.try_with(|a| a.set(a.get() + 1));
        }
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn measure(f: impl FnOnce()) -> u64 {
    ALLOCATIONS.with(|a| a.set(0));
    MEASURING.with(|m| m.set(true));
    f();
    MEASURING.with(|m| m.set(false));
    ALLOCATIONS.with(|a| a.get())
}

#[test]
fn the_control_step_does_not_allocate() {
    // The counter does count.
    assert!(measure(|| drop(std::hint::black_box(vec![1u8; 8]))) > 0);
    let j1: JointId = "J1".parse().unwrap();
    let cfg = SystemConfig::embedded().unwrap();
    let actuator = cfg.joint_actuator("J1").unwrap();
    // The supervisor's setpoints also carry the pose's inertia, swept over J1's table, for
    // an agent that schedules over it (its switches are on the control path).
    for (source, scheduled) in [
        (SetpointSource::Supervisor, false),
        (SetpointSource::Local(SetpointProfile::PAPER), false),
        (SetpointSource::Supervisor, true),
    ] {
        let mut params = AgentParams::new(j1);
        params.setpoint = source;
        params.gain_schedule = cfg.joints["J1"].gain_schedule.filter(|_| scheduled);
        let mut core = AgentCore::new(actuator, params).unwrap();
        // Allocated here, before the loop, as `joint-agent run` does at start-up.
        let mut recorder = Recorder::new(1.0, 1000.0, 8).unwrap();
        let mut dumps = 0;
        let ms = 1_000_000u64;
        let allocations = measure(|| {
            for tick in 0..3000u64 {
                let now = tick * ms;
                if tick < 1000 {
                    let sp = Setpoint {
                        joint: j1,
                        seq: tick + 1,
                        timestamp_ns: now,
                        tau_l_d_nm: 5.0,
                        tau_g_nm: 2.0,
                        tau_s_d_dot_nm_per_s: None,
                        link_inertia_kg_m2: Some(
                            0.4 * 4.5_f64.powf((tick as f64 * 0.003).sin().abs()),
                        ),
                    };
                    let ok = core.on_setpoint(&sp, now).is_ok();
                    recorder.record(&core, now, Event::Setpoint(sp), ok, false);
                }
                if tick == 500 {
                    recorder.request();
                }
                if let Some(dump) = recorder.poll() {
                    dumps += 1;
                    // The writer thread's part (encoding) is not on the control path.
                    recorder.give_back(std::hint::black_box(dump).into_buffer());
                }
                // After tick 1000 the setpoint goes stale: the protective stop runs too.
                let sample = SensorSample {
                    joint: j1,
                    seq: tick + 1,
                    timestamp_ns: now,
                    tick,
                    tau_s_nm: (tick as f64 * 0.01).sin() * 10.0,
                    theta_m_rad: 0.0,
                    theta_m_dot_rad_per_s: 0.01,
                    theta_l_rad: 0.0,
                };
                let command = core.on_sensor(&sample, now).unwrap();
                recorder.record(&core, now, Event::Sensor(sample), true, true);
                std::hint::black_box(command);
                let zero = core.on_tick(now + ms / 2);
                recorder.record(&core, now + ms / 2, Event::Tick, true, zero.is_some());
                std::hint::black_box(zero);
                std::hint::black_box(core.state());
            }
        });
        assert_eq!(allocations, 0, "{source:?}, scheduled {scheduled}");
        if scheduled {
            let switches = core.schedule().unwrap().state().switches;
            assert!(switches >= 4, "{switches} switches");
        }
        assert!(recorder.counters().records > 3000);
        // The request (both sources) and the stale setpoint's fault (supervisor only).
        let expected = if source == SetpointSource::Supervisor {
            2
        } else {
            1
        };
        assert_eq!(dumps, expected, "{source:?}: {:?}", recorder.counters());
        assert!(core.counters().samples == 3000);
    }
}

/// An outbox that only counts, so the measurement sees the node's allocations alone.
#[derive(Default)]
struct Counted {
    published: u64,
}

impl protocol::node::Outbox for Counted {
    fn publish(&mut self, _: protocol::node::PublicationId, payload: &[u8]) {
        self.published += 1;
        std::hint::black_box(payload);
    }
    fn reply(&mut self, _: protocol::node::QueryId, payload: &[u8]) {
        std::hint::black_box(payload);
    }
}

/// The node's per-sample path allocates nothing either: decoding the sample and the
/// setpoint, the step, the command and the state report, the black box, the late gate of
/// a receive-thread agent, and the time-keeping between statuses (the 10 Hz status and
/// info are the only allocations, outside this measurement).
#[test]
fn the_node_step_does_not_allocate() {
    use joint_agent::node::{AgentNode, NodeConfig};
    let j1: JointId = "J1".parse().unwrap();
    let cfg = SystemConfig::embedded().unwrap();
    let actuator = cfg.joint_actuator("J1").unwrap();
    let ms = 1_000_000u64;
    for shed_late_samples in [false, true] {
        let core = AgentCore::new(actuator, AgentParams::new(j1)).unwrap();
        let mut node = AgentNode::new(
            core,
            NodeConfig {
                keys: protocol::Keys::new("rehabexos").unwrap(),
                state_every: 4,
                status_interval_ns: u64::MAX / 2,
                duration_ns: None,
                max_samples: None,
                shed_late_samples,
                recorder: Some(Recorder::new(1.0, 1000.0, 8).unwrap()),
            },
        );
        let payloads: Vec<(Vec<u8>, Vec<u8>)> = (0..2000u64)
            .map(|tick| {
                let sp = Setpoint {
                    joint: j1,
                    seq: tick + 1,
                    timestamp_ns: tick * ms,
                    tau_l_d_nm: 5.0,
                    tau_g_nm: 2.0,
                    tau_s_d_dot_nm_per_s: None,
                    link_inertia_kg_m2: None,
                };
                let sample = SensorSample {
                    joint: j1,
                    seq: tick + 1,
                    timestamp_ns: tick * ms,
                    tick,
                    tau_s_nm: (tick as f64 * 0.01).sin() * 10.0,
                    theta_m_rad: 0.0,
                    theta_m_dot_rad_per_s: 0.01,
                    theta_l_rad: 0.0,
                };
                (
                    protocol::encode(&sp).unwrap(),
                    protocol::encode(&sample).unwrap(),
                )
            })
            .collect();
        let mut out = Counted::default();
        let allocations = measure(|| {
            for (tick, (setpoint, sample)) in (0u64..).zip(&payloads) {
                let now = tick * ms + 100_000;
                // Every 100th sample arrives 3 periods late: held for the visit.
                let arrival = if tick % 100 == 50 { now + 3 * ms } else { now };
                if tick % 4 == 0 {
                    node.on_setpoint_payload(arrival, setpoint, &mut out);
                }
                node.on_sensor_payload(arrival, sample, &mut out);
                node.step_late_held(arrival + ms / 2, &mut out);
                node.keep_time(arrival + ms / 2, &mut out);
            }
        });
        assert_eq!(allocations, 0, "shedding late samples: {shed_late_samples}");
        assert_eq!(node.core().counters().samples, 2000);
        let held = node.counters().sensor_stepped_late;
        assert_eq!(held > 0, shed_late_samples, "late samples held: {held}");
        // A command per sample and a state every 4th.
        assert!(out.published >= 2500, "{}", out.published);
    }
}
