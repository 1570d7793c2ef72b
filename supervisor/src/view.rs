//! The status view: the supervisor's status document rendered as a table a terminal can
//! show (one line per joint), used by `supervisor watch` and `supervisor status`.

use protocol::status::supervisor::{JointView, SupervisorStatus};

fn num(value: Option<f64>, scale: f64, width: usize, precision: usize) -> String {
    match value {
        Some(x) => format!("{:>width$.precision$}", x * scale),
        None => format!("{:>width$}", "-"),
    }
}

fn joint_line(name: &str, j: &JointView) -> String {
    let alive = if j.alive { "yes" } else { "LOST" };
    let mut notes: Vec<String> = j.limited.clone();
    for (what, faults) in [("latched", &j.faults_latched), ("active", &j.faults_active)] {
        if let Some(faults) = faults.as_deref()
            && faults != "none"
        {
            notes.push(format!("{what} {faults}"));
        }
    }
    format!(
        "{name:<6} {alive:<5} {} {} {} {} {} {} {} {} {:>5} {:>5}  {}\n",
        num(j.theta_l_rad, 180.0 / std::f64::consts::PI, 10, 2),
        num(j.tau_s_nm, 1.0, 9, 2),
        num(j.tau_s_d_nm, 1.0, 10, 2),
        num(j.tau_l_d_nm, 1.0, 10, 2),
        num(j.tau_g_nm, 1.0, 9, 2),
        num(j.error_nm, 1.0, 7, 2),
        num(j.tau_m_nm, 1.0, 9, 2),
        num(j.jitter_p99_us, 1.0, 9, 0),
        j.late.unwrap_or(0),
        j.missed.unwrap_or(0),
        if notes.is_empty() {
            String::from("-")
        } else {
            notes.join(", ")
        },
    )
}

/// The table for one status document.
pub fn render(status: &SupervisorStatus) -> String {
    let mut out = String::new();
    let causes = status.causes.join("; ");
    out.push_str(&format!(
        "supervisor {} | t {:.2} s | exercise {}{} | plant {}{}\n",
        status.mode.name(),
        status.time_s,
        status.exercise.as_deref().unwrap_or("-"),
        if status.ramping { " (ramping)" } else { "" },
        if status.plant_alive { "ok" } else { "LOST" },
        if causes.is_empty() {
            String::new()
        } else {
            format!(" | stopped: {causes}")
        },
    ));
    out.push_str(
        "joint  alive  angle_deg  tau_s_Nm  tau_sD_Nm  tau_lD_Nm  tau_g_Nm  err_Nm  tau_m_Nm  jit99_us  late  miss  limits / faults\n",
    );
    for (name, j) in &status.joints {
        out.push_str(&joint_line(name, j));
    }
    if let Some(f) = &status.patient_force
        && let Some(v) = f.force_n
    {
        out.push_str(&format!(
            "patient force at {}: [{:+.1}, {:+.1}, {:+.1}] N, |F| {:.1} N{}\n",
            f.point,
            v[0],
            v[1],
            v[2],
            f.magnitude_n.unwrap_or(0.0),
            if f.observable_directions < 3 {
                format!(
                    " ({} of 3 directions observable at this pose)",
                    f.observable_directions
                )
            } else {
                String::new()
            }
        ));
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A joint that has reported nothing yet, as the supervisor writes it.
    fn silent_joint() -> serde_json::Value {
        json!({"alive": false, "theta_l_rad": null, "theta_l_dot_rad_per_s": 0.0,
               "tau_s_nm": null, "tau_s_hat_nm": null, "tau_lg_hat_nm": null,
               "tau_l_hat_nm": null, "tau_m_nm": null, "tau_s_d_nm": null,
               "tau_l_d_nm": null, "tau_g_nm": null, "error_nm": null, "limited": [],
               "limit_events": 0, "faults_active": null, "faults_latched": null,
               "sensor_tick": null, "jitter_p99_us": null, "late": null, "missed": null})
    }

    fn status(
        mode: &str,
        joints: serde_json::Value,
        patient_force: serde_json::Value,
    ) -> SupervisorStatus {
        serde_json::from_value(json!({
            "mode": mode, "pacing": "realtime", "time_s": 1.5, "exercise": null,
            "ramping": false, "handle_force_limited": false, "patient_force": patient_force,
            "causes": ["joint agent J3 lost (liveliness token gone)"], "detections": [],
            "plant_alive": true, "joints": joints,
            "counters": {"steps": 0, "states": 0, "states_replayed": 0,
                         "states_unknown_joint": 0, "setpoints": 0, "commands": 0,
                         "limit_events": 0, "exercise_changes": 0, "operator_refused": 0,
                         "stops_resent": 0}
        }))
        .unwrap()
    }

    #[test]
    fn renders_a_line_per_joint_with_faults_and_limits() {
        let status = status(
            "protective-stop",
            json!({
                "J1": {"alive": true, "theta_l_rad": 0.5, "theta_l_dot_rad_per_s": 0.0,
                       "tau_s_nm": 10.0, "tau_s_hat_nm": 10.0, "tau_lg_hat_nm": 10.0,
                       "tau_l_hat_nm": 0.0, "tau_s_d_nm": 10.5, "tau_l_d_nm": 0.0,
                       "tau_g_nm": 10.5, "error_nm": -0.5, "tau_m_nm": 12.0,
                       "jitter_p99_us": 40.0, "late": 1, "missed": 0, "limited": ["wall"],
                       "limit_events": 1, "sensor_tick": 1500,
                       "faults_latched": "ProtectiveStop", "faults_active": "none"},
                "J3": silent_joint()
            }),
            json!(null),
        );
        let table = render(&status);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4, "{table}");
        assert!(lines[0].contains("protective-stop") && lines[0].contains("J3 lost"));
        assert!(lines[2].starts_with("J1") && lines[2].contains("28.65"));
        assert!(lines[2].contains("wall") && lines[2].contains("latched ProtectiveStop"));
        assert!(!lines[2].contains("active"), "{table}");
        assert!(lines[3].contains("LOST"));
    }

    #[test]
    fn shows_the_patient_force_and_what_it_cannot_see() {
        let mut status = status(
            "running",
            json!({}),
            json!({"point": "upper_arm_cuff", "force_n": [1.0, -2.5, 0.0],
                   "magnitude_n": 2.69, "filter_s": 0.1, "force_raw_n": [1.0, -2.5, 0.0],
                   "observable_directions": 2, "min_singular_value_m": 0.0,
                   "residual_nm": 0.0, "unobservable_direction": [0.0, 0.0, 1.0]}),
        );
        status.exercise = Some("handle-assist".to_owned());
        let text = render(&status);
        assert!(
            text.contains("patient force at upper_arm_cuff: [+1.0, -2.5, +0.0] N, |F| 2.7 N (2 of 3 directions observable"),
            "{text}"
        );
    }
}
