//! Costs of the regulator: one control step (goal: under 100 ns) and one full design
//! (continuous and discrete, as done at start-up). `cargo bench -p joint-agent`.

// A benchmark that cannot set up has nothing to measure: failing loudly is right.
#![allow(clippy::expect_used)]

use divan::black_box;
use joint_agent::{
    JointModel, Law, Regulator, StepInput, TorqueLimits, Tuning, design_continuous, design_discrete,
};

fn main() {
    divan::main();
}

fn ag1() -> (JointModel, Tuning) {
    let config = protocol::SystemConfig::embedded().expect("embedded config");
    let a = config.actuator("ag1").expect("ag1");
    (
        JointModel::from_actuator(a).expect("model"),
        Tuning::from_actuator(a).expect("tuning"),
    )
}

#[divan::bench]
fn regulator_step(bencher: divan::Bencher) {
    let (model, tuning) = ag1();
    let d = design_discrete(&model, &tuning, &Law::Jtf1.spec(), 1e-3).expect("design");
    let limits = TorqueLimits::new(200.0, 20000.0).expect("limits");
    let mut reg = Regulator::from_discrete(&d, limits, None);
    let mut i = 0u64;
    bencher.bench_local(move || {
        i = i.wrapping_add(1);
        let input = StepInput {
            tau_s_measured_nm: (i % 100) as f64 * 0.01,
            motor_velocity_rad_per_s: 0.1,
            tau_s_d_nm: 5.0,
            tau_s_d_rate_nm_per_s: 0.0,
            deflection_rad: None,
        };
        black_box(reg.step(black_box(&input)))
    });
}

#[divan::bench(args = [Law::Jtf1, Law::Jtf1Rate])]
fn full_design(law: Law) {
    let (model, tuning) = ag1();
    let spec = law.spec();
    black_box(design_continuous(&model, &tuning, &spec).expect("continuous"));
    black_box(design_discrete(&model, &tuning, &spec, 1e-3).expect("discrete"));
}
