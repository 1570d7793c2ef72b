//! The status view: the supervisor's status JSON rendered as a table a terminal can show
//! (one line per joint), used by `supervisor watch` and `supervisor status`.

use serde_json::Value;

fn num(v: &Value, key: &str, scale: f64, width: usize, precision: usize) -> String {
    match v.get(key).and_then(Value::as_f64) {
        Some(x) => format!("{:>width$.precision$}", x * scale),
        None => format!("{:>width$}", "-"),
    }
}

fn text<'a>(v: &'a Value, key: &str) -> &'a str {
    v.get(key).and_then(Value::as_str).unwrap_or("-")
}

/// The table for one status message.
pub fn render(status: &Value) -> String {
    let mut out = String::new();
    let causes = status
        .get("causes")
        .and_then(Value::as_array)
        .map(|c| {
            c.iter()
                .filter_map(Value::as_str)
                .collect::<Vec<_>>()
                .join("; ")
        })
        .unwrap_or_default();
    out.push_str(&format!(
        "supervisor {} | t {:.2} s | exercise {}{} | plant {}{}\n",
        text(status, "mode"),
        status.get("time_s").and_then(Value::as_f64).unwrap_or(0.0),
        text(status, "exercise"),
        if status.get("ramping").and_then(Value::as_bool) == Some(true) {
            " (ramping)"
        } else {
            ""
        },
        if status.get("plant_alive").and_then(Value::as_bool) == Some(false) {
            "LOST"
        } else {
            "ok"
        },
        if causes.is_empty() {
            String::new()
        } else {
            format!(" | stopped: {causes}")
        },
    ));
    out.push_str(
        "joint  alive  angle_deg  tau_s_Nm  tau_sD_Nm  tau_lD_Nm  tau_g_Nm  err_Nm  tau_m_Nm  jit99_us  late  miss  limits / faults\n",
    );
    if let Some(joints) = status.get("joints").and_then(Value::as_object) {
        for (name, j) in joints {
            let alive = if j.get("alive").and_then(Value::as_bool) == Some(true) {
                "yes"
            } else {
                "LOST"
            };
            let mut notes: Vec<String> = j
                .get("limited")
                .and_then(Value::as_array)
                .map(|l| {
                    l.iter()
                        .filter_map(Value::as_str)
                        .map(String::from)
                        .collect()
                })
                .unwrap_or_default();
            let latched = text(j, "faults_latched");
            if latched != "-" && latched != "none" {
                notes.push(format!("latched {latched}"));
            }
            let active = text(j, "faults_active");
            if active != "-" && active != "none" {
                notes.push(format!("active {active}"));
            }
            out.push_str(&format!(
                "{name:<6} {alive:<5} {} {} {} {} {} {} {} {} {:>5} {:>5}  {}\n",
                num(j, "theta_l_rad", 180.0 / std::f64::consts::PI, 10, 2),
                num(j, "tau_s_nm", 1.0, 9, 2),
                num(j, "tau_s_d_nm", 1.0, 10, 2),
                num(j, "tau_l_d_nm", 1.0, 10, 2),
                num(j, "tau_g_nm", 1.0, 9, 2),
                num(j, "error_nm", 1.0, 7, 2),
                num(j, "tau_m_nm", 1.0, 9, 2),
                num(j, "jitter_p99_us", 1.0, 9, 0),
                j.get("late").and_then(Value::as_u64).unwrap_or(0),
                j.get("missed").and_then(Value::as_u64).unwrap_or(0),
                if notes.is_empty() {
                    String::from("-")
                } else {
                    notes.join(", ")
                },
            ));
        }
    }
    if let Some(f) = status.get("patient_force").filter(|f| !f.is_null()) {
        let v: Vec<f64> = f
            .get("force_n")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        if v.len() == 3 {
            let observable = f
                .get("observable_directions")
                .and_then(Value::as_u64)
                .unwrap_or(0);
            out.push_str(&format!(
                "patient force at {}: [{:+.1}, {:+.1}, {:+.1}] N, |F| {:.1} N{}\n",
                text(f, "point"),
                v[0],
                v[1],
                v[2],
                f.get("magnitude_n").and_then(Value::as_f64).unwrap_or(0.0),
                if observable < 3 {
                    format!(" ({observable} of 3 directions observable at this pose)")
                } else {
                    String::new()
                }
            ));
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn renders_a_line_per_joint_with_faults_and_limits() {
        let status = json!({
            "mode": "protective-stop", "time_s": 1.5, "exercise": null, "ramping": false,
            "plant_alive": true, "causes": ["joint agent J3 lost (liveliness token gone)"],
            "joints": {
                "J1": {"alive": true, "theta_l_rad": 0.5, "tau_s_nm": 10.0, "tau_s_d_nm": 10.5,
                       "tau_l_d_nm": 0.0, "tau_g_nm": 10.5, "error_nm": -0.5, "tau_m_nm": 12.0,
                       "jitter_p99_us": 40.0, "late": 1, "missed": 0, "limited": ["wall"],
                       "faults_latched": "ProtectiveStop", "faults_active": "none"},
                "J3": {"alive": false}
            }
        });
        let table = render(&status);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4, "{table}");
        assert!(lines[0].contains("protective-stop") && lines[0].contains("J3 lost"));
        assert!(lines[2].starts_with("J1") && lines[2].contains("28.65"));
        assert!(lines[2].contains("wall") && lines[2].contains("latched ProtectiveStop"));
        assert!(lines[3].contains("LOST"));
    }

    #[test]
    fn shows_the_patient_force_and_what_it_cannot_see() {
        let status = json!({
            "mode": "running", "time_s": 3.0, "exercise": "handle-assist", "ramping": false,
            "plant_alive": true, "causes": [], "joints": {},
            "patient_force": {"point": "upper_arm_cuff", "force_n": [1.0, -2.5, 0.0],
                "magnitude_n": 2.69, "observable_directions": 2}
        });
        let text = render(&status);
        assert!(
            text.contains("patient force at upper_arm_cuff: [+1.0, -2.5, +0.0] N, |F| 2.7 N (2 of 3 directions observable"),
            "{text}"
        );
    }
}
