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
    for source in [
        SetpointSource::Supervisor,
        SetpointSource::Local(SetpointProfile::PAPER),
    ] {
        let mut params = AgentParams::new(j1);
        params.setpoint = source;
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
        assert_eq!(allocations, 0, "{source:?}");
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
