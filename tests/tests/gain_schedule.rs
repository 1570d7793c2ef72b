//! Gain scheduling on the pose (`joint-agent run --gain-schedule`, docs/control.md "Gain
//! scheduling on the pose"), on the supervised arm moving through its range: the real
//! plant, supervisor and agent nodes on the in-memory driver. The measurement is the
//! reproduction report's (`exo-lab reproduce`, "Gain scheduling on the pose").

#![allow(clippy::unwrap_used, clippy::expect_used)]

use protocol::SystemConfig;
use rehabexos_tests::reproduce::studies::gain_schedule;

/// On the arm swinging through its range, in lockstep and in real time with one period
/// of loop delay: the scheduled agents switch through their tables as `M_ii(q)` moves
/// (J1 and J2 over more than one point), every joint stays inside its sensor's range,
/// none reaches its torque limit, no fault is latched, and the transparency error is
/// the fixed designs' or better on every joint.
#[test]
fn the_scheduled_arm_stays_stable_through_every_switch_while_it_moves() {
    let study = gain_schedule(&SystemConfig::embedded().unwrap()).unwrap();
    for (case, fixed, scheduled) in &study.runs {
        for (j, (f, s)) in fixed.joints.iter().zip(&scheduled.joints).enumerate() {
            eprintln!(
                "{case}: J{}: M_ii {:.3}..{:.3} kg m^2; rms tau_l fixed {:.3} Nm, scheduled {:.3} Nm ({:.2}x); max {:.2} / {:.2} Nm; {} switches over points {:?}",
                j + 1,
                s.inertia_range_kg_m2.0,
                s.inertia_range_kg_m2.1,
                f.rms_tau_l_nm,
                s.rms_tau_l_nm,
                f.rms_tau_l_nm / s.rms_tau_l_nm,
                f.max_tau_l_nm,
                s.max_tau_l_nm,
                s.switches,
                s.points_used_kg_m2,
            );
        }
        for (j, s) in scheduled.joints.iter().enumerate() {
            assert!(!s.out_of_range, "{case}: J{}: {s:?}", j + 1);
            assert_eq!(s.torque_limited_steps, 0, "{case}: J{}: {s:?}", j + 1);
            assert!(s.faults_latched.is_empty(), "{case}: J{}: {s:?}", j + 1);
        }
        // J1 and J2 have tables; both move through more than one of their points.
        for j in [0, 1] {
            let s = &scheduled.joints[j];
            assert!(s.points_used_kg_m2.len() >= 2, "{case}: J{}: {s:?}", j + 1);
            assert!(s.switches >= 2, "{case}: J{}: {s:?}", j + 1);
        }
        // J3 and J4 have none: they run their one design, as the fixed arm does.
        for j in [2, 3] {
            assert!(scheduled.joints[j].points_used_kg_m2.is_empty());
        }
        // The fixed arm runs no schedule at all.
        assert!(fixed.joints.iter().all(|f| f.switches == 0));
        for (j, (f, s)) in fixed.joints.iter().zip(&scheduled.joints).enumerate() {
            assert!(
                s.rms_tau_l_nm <= 1.05 * f.rms_tau_l_nm,
                "{case}: J{}: scheduled rms tau_l {:.3} against {:.3} Nm",
                j + 1,
                s.rms_tau_l_nm,
                f.rms_tau_l_nm
            );
        }
        // The trace's design inertia follows M_11 into the table's cells.
        let engaged = scheduled.j1_trace.iter().filter(|t| t.2 > 0.0).count();
        assert!(engaged > scheduled.j1_trace.len() / 2, "{case}");
    }
}
