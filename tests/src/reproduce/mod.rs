//! `exo-lab reproduce --out DIR`: the paper's identification, Fig. 7 and Fig. 8 re-run
//! with the real regulator against the real plant, the paper's tuning claims as sweeps,
//! the delay margin, robustness to plant mismatch, and the search for a better design;
//! written as `report.md`, `metrics.json` and PNG plots. Every number in the report is
//! computed by this run.

pub mod identification;
pub mod lossy;
pub mod plot;
pub mod studies;

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use joint_agent::Law;
use protocol::SystemConfig;
use serde_json::{Value, json};

use crate::study::{Metrics, States};
use plot::{Chart, Scale, Series, decimate, line_chart};
use studies::{Beyond, DelayMargin, Fig7, Fig8, Robustness, SweepPoint, Tuning3};

/// Everything the report holds.
pub struct Report {
    pub identification: identification::IdentificationStudy,
    pub jm_kg_m2: f64,
    pub fig7: Fig7,
    pub fig8: Fig8,
    pub tuning: Tuning3,
    pub delay: Vec<DelayMargin>,
    pub robustness: Vec<Robustness>,
    pub beyond: Beyond,
    pub three_ways: Vec<studies::ThreeWays>,
    pub deflection: studies::DeflectionStudy,
    pub transparency: studies::TransparencyStudy,
    pub gain_schedule: studies::GainScheduleStudy,
    pub lost_samples: lossy::LostSamplesStudy,
    pub seconds: Vec<(&'static str, f64)>,
}

fn timed<T>(
    name: &'static str,
    seconds: &mut Vec<(&'static str, f64)>,
    progress: &mut dyn FnMut(&str),
    f: impl FnOnce() -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    let t0 = Instant::now();
    let out = f().with_context(|| format!("study {name}"))?;
    let s = t0.elapsed().as_secs_f64();
    seconds.push((name, s));
    progress(&format!("{name}: done in {s:.1} s"));
    Ok(out)
}

/// Runs every study; `progress` gets one line per study.
pub fn run_all(config: &SystemConfig, progress: &mut dyn FnMut(&str)) -> anyhow::Result<Report> {
    let mut seconds = Vec::new();
    let (identification, jm_kg_m2) = timed("identification", &mut seconds, progress, || {
        identification::run(config, 1)
    })?;
    let fig7 = timed("fig7", &mut seconds, progress, || studies::fig7(config))?;
    let fig8 = timed("fig8", &mut seconds, progress, || studies::fig8(config))?;
    let tuning = timed("tuning", &mut seconds, progress, || studies::tuning(config))?;
    let delay = timed("delay-margin", &mut seconds, progress, || {
        studies::delay_margins(config)
    })?;
    let robustness = timed("robustness", &mut seconds, progress, || {
        studies::robustness(config)
    })?;
    let beyond = timed("beyond", &mut seconds, progress, || studies::beyond(config))?;
    let three_ways = timed("three-ways", &mut seconds, progress, || {
        studies::three_ways(config)
    })?;
    let deflection = timed("deflection", &mut seconds, progress, || {
        studies::deflection(config)
    })?;
    let transparency = timed("transparency", &mut seconds, progress, || {
        studies::transparency(config)
    })?;
    let gain_schedule = timed("gain-schedule", &mut seconds, progress, || {
        studies::gain_schedule(config)
    })?;
    let lost_samples = timed("lost-samples", &mut seconds, progress, || {
        lossy::lost_samples(config)
    })?;
    Ok(Report {
        lost_samples,
        deflection,
        transparency,
        gain_schedule,
        identification,
        jm_kg_m2,
        fig7,
        fig8,
        tuning,
        delay,
        robustness,
        beyond,
        three_ways,
        seconds,
    })
}

fn metrics_json(m: &Metrics) -> Value {
    json!(m)
}

/// `metrics.json`: the figures under stable names
/// (`identification.natural_frequency_hz`, `fig7.<law>.<states>.max_abs_error_nm`, ...).
pub fn metrics(r: &Report) -> Value {
    let id = &r.identification;
    let mut fig7 = serde_json::Map::new();
    for (law, ee) in &r.fig7.laws {
        fig7.insert(
            law.name().to_owned(),
            json!({ "exact": metrics_json(&ee.exact), "estimated": metrics_json(&ee.estimated) }),
        );
    }
    let mut fig8 = serde_json::Map::new();
    for (law, m) in &r.fig8.laws {
        fig8.insert(law.name().to_owned(), metrics_json(m));
    }
    fig8.insert("paper".into(), json!(studies::FIG8_PAPER));
    json!({
        "identification": {
            "natural_frequency_hz": id.estimate.natural_frequency_hz,
            "c_nms_per_rad": id.estimate.c_nms_per_rad,
            "k_nm_per_rad": id.estimate.k_nm_per_rad,
            "damping_ratio": id.estimate.damping_ratio,
            "peak_frequency_hz": id.estimate.peak_frequency_hz,
            "half_power_bandwidth_hz": id.estimate.half_power_bandwidth_hz,
            "true": id.truth,
            "frequency_error_pct": id.frequency_error_pct,
            "damping_error_pct": id.damping_error_pct,
            "stiffness_error_pct": id.stiffness_error_pct,
        },
        "fig7": fig7,
        "fig8": fig8,
        "tuning": r.tuning,
        "delay_margin": r.delay,
        "robustness": r.robustness,
        "beyond": r.beyond,
        "three_ways": r.three_ways,
        "deflection": r.deflection,
        "transparency": r.transparency,
        "gain_schedule": r.gain_schedule,
        "lost_samples": r.lost_samples,
        "study_seconds": r.seconds.iter().map(|(n, s)| ((*n).to_owned(), json!(s))).collect::<serde_json::Map<_, _>>(),
    })
}

fn states_name(s: States) -> &'static str {
    match s {
        States::Exact => "exact",
        States::Estimated => "estimated",
    }
}

fn sweep_series(name: &str, pts: &[SweepPoint], y: impl Fn(&SweepPoint) -> f64) -> Series {
    Series::new(name, pts.iter().map(|p| (p.value, y(p))).collect())
}

fn extra(p: &SweepPoint, key: &str) -> f64 {
    p.extra.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

fn chart<'a>(title: &'a str, x: &'a str, y: &'a str, xs: Scale, ys: Scale) -> Chart<'a> {
    Chart {
        title,
        x_label: x,
        y_label: y,
        x_scale: xs,
        y_scale: ys,
    }
}

/// Writes the PNG plots into `dir`.
pub fn plots(r: &Report, dir: &Path) -> anyhow::Result<()> {
    let png = |name: &str, c: &Chart<'_>, s: &[Series]| -> anyhow::Result<()> {
        line_chart(&dir.join(name), c, s).map_err(|e| anyhow::anyhow!("plot {name}: {e}"))
    };
    let lin = Scale::Linear;
    let log = Scale::Log;
    // Identification.
    let id = &r.identification;
    let measured: Vec<(f64, f64)> = id
        .frf
        .iter()
        .map(|p| (p.frequency_hz, p.magnitude))
        .collect();
    let model: Vec<(f64, f64)> = id
        .frf
        .iter()
        .map(|p| {
            (
                p.frequency_hz,
                identification::model_magnitude(&id.truth, r.jm_kg_m2, p.frequency_hz),
            )
        })
        .collect();
    png(
        "identification_bode.png",
        &chart(
            "Identification: |tau_s / tau_m| from a 10 Nm chirp (noise, friction)",
            "frequency (Hz)",
            "magnitude",
            log,
            log,
        ),
        &[
            Series::new("estimated from the samples", measured),
            Series::new("true plant (linear model)", model),
        ],
    )?;
    // Fig. 7 error traces.
    for states in [States::Exact, States::Estimated] {
        let series: Vec<Series> = r
            .fig7
            .runs
            .iter()
            .filter(|(_, s, _)| *s == states)
            .map(|(law, _, res)| {
                Series::new(
                    law.name(),
                    decimate(res.trace.iter().map(|t| (t.time_s, t.error_nm)), 5),
                )
            })
            .collect();
        let title = format!(
            "Fig. 7: tracking error tau_s - tau_s^D, {} states",
            states_name(states)
        );
        png(
            &format!("fig7_error_{}.png", states_name(states)),
            &chart(&title, "time (s)", "error (Nm)", lin, lin),
            &series,
        )?;
    }
    // Fig. 8.
    if let Some((_, jtf1)) = r.fig8.runs.iter().find(|(l, _)| *l == Law::Jtf1) {
        let t = &jtf1.trace;
        let window = |f: &dyn Fn(&crate::study::TraceRow) -> f64| {
            decimate(
                t.iter()
                    .filter(|x| (10.0..12.0).contains(&x.time_s))
                    .map(|x| (x.time_s, f(x))),
                2,
            )
        };
        png(
            "fig8_tau_s.png",
            &chart(
                "Fig. 8 (JTF1): tau_s measured vs estimated, 10-12 s",
                "time (s)",
                "Nm",
                lin,
                lin,
            ),
            &[
                Series::new("measured", window(&|x| x.tau_s_measured_nm)),
                Series::new("estimated", window(&|x| x.tau_s_hat_nm)),
                Series::new("true", window(&|x| x.tau_s_nm)),
            ],
        )?;
        png(
            "fig8_tau_l.png",
            &chart(
                "Fig. 8 (JTF1): tau_l true vs estimated",
                "time (s)",
                "Nm",
                lin,
                lin,
            ),
            &[
                Series::new(
                    "true tau_l + tau_g",
                    decimate(t.iter().map(|x| (x.time_s, x.tau_lg_nm)), 10),
                ),
                Series::new(
                    "estimate",
                    decimate(t.iter().map(|x| (x.time_s, x.disturbance_hat_nm)), 10),
                ),
            ],
        )?;
        png(
            "fig8_tau_m.png",
            &chart("Fig. 8 (JTF1): motor torque", "time (s)", "Nm", lin, lin),
            &[Series::new(
                "tau_m",
                decimate(t.iter().map(|x| (x.time_s, x.tau_m_nm)), 10),
            )],
        )?;
    }
    let errors: Vec<Series> = r
        .fig8
        .runs
        .iter()
        .filter(|(l, _)| matches!(l, Law::Jtf1 | Law::LqgHi))
        .map(|(l, res)| {
            Series::new(
                l.name(),
                decimate(res.trace.iter().map(|x| (x.time_s, x.error_nm)), 5),
            )
        })
        .collect();
    png(
        "fig8_error.png",
        &chart(
            "Fig. 8: tracking error tau_s - tau_s^D",
            "time (s)",
            "error (Nm)",
            lin,
            lin,
        ),
        &errors,
    )?;
    // Tuning.
    let tu = &r.tuning;
    png(
        "tuning_q1.png",
        &chart(
            "Larger q1: smaller error (Fig. 7, q2 = 0.1)",
            "q1",
            "max |e| (Nm)",
            log,
            log,
        ),
        &[
            sweep_series("exact states", &tu.q1_exact, |p| p.max_abs_error_nm),
            sweep_series("estimated states", &tu.q1_estimated, |p| p.max_abs_error_nm),
        ],
    )?;
    png(
        "tuning_q1_effort.png",
        &chart(
            "Effort against q1 (Fig. 7, estimated)",
            "q1",
            "Nm",
            log,
            lin,
        ),
        &[
            sweep_series("peak tau_m", &tu.q1_estimated, |p| p.peak_motor_torque_nm),
            sweep_series("rms tau_m", &tu.q1_estimated, |p| p.rms_motor_torque_nm),
        ],
    )?;
    png(
        "tuning_q2_over_q1.png",
        &chart(
            "Larger q2/q1: a better damped loop (q1 = 500)",
            "q2 / q1",
            "",
            log,
            lin,
        ),
        &[
            sweep_series("closed-loop min damping ratio", &tu.q2_over_q1, |p| {
                extra(p, "closed_loop_min_damping_ratio")
            }),
            sweep_series("Fig. 7 max |e| (Nm)", &tu.q2_over_q1, |p| {
                p.max_abs_error_nm
            }),
        ],
    )?;
    png(
        "tuning_v_over_w.png",
        &chart(
            "Larger V/W: faster but noisier estimates (Fig. 8)",
            "V / W",
            "",
            log,
            log,
        ),
        &[
            sweep_series("observer time constant (ms)", &tu.v_over_w, |p| {
                extra(p, "observer_time_constant_ms")
            }),
            sweep_series("rms tau_s estimate error (Nm)", &tu.v_over_w, |p| {
                extra(p, "rms_tau_s_estimate_error_nm")
            }),
            sweep_series("max |e| (Nm)", &tu.v_over_w, |p| p.max_abs_error_nm),
        ],
    )?;
    // Delay.
    let delay_series = |f: &dyn Fn(&DelayMargin) -> &Vec<f64>| -> Vec<Series> {
        r.delay
            .iter()
            .map(|d| {
                Series::new(
                    d.law,
                    studies::DELAYS
                        .iter()
                        .zip(f(d))
                        .filter(|(_, e)| e.is_finite())
                        .map(|(&k, &e)| (k as f64, e))
                        .collect(),
                )
            })
            .collect()
    };
    png(
        "delay_fig7.png",
        &chart(
            "Fig. 7 (estimated): max |e| against transport delay",
            "delay (periods of 1 ms)",
            "max |e| (Nm)",
            lin,
            log,
        ),
        &delay_series(&|d| &d.fig7_max_error_by_delay_nm),
    )?;
    png(
        "delay_fig8.png",
        &chart(
            "Fig. 8: max |e| against transport delay",
            "delay (periods of 1 ms)",
            "max |e| (Nm)",
            lin,
            log,
        ),
        &delay_series(&|d| &d.fig8_max_error_by_delay_nm),
    )?;
    // Robustness: one curve per law, a diverged run left out.
    let robustness = |pick: &dyn Fn(&Robustness) -> &Vec<SweepPoint>| -> Vec<Series> {
        r.robustness
            .iter()
            .map(|x| {
                sweep_series(x.law, pick(x), |p| {
                    if p.diverged {
                        f64::NAN
                    } else {
                        p.max_abs_error_nm
                    }
                })
            })
            .collect()
    };
    png(
        "robustness_jl.png",
        &chart(
            "Fig. 8 against link-inertia mismatch",
            "plant Jl / design Jl",
            "max |e| (Nm)",
            log,
            log,
        ),
        &robustness(&|x| &x.jl_scale),
    )?;
    png(
        "robustness_k.png",
        &chart(
            "Fig. 8 against stiffness mismatch",
            "plant k / design k",
            "max |e| (Nm)",
            lin,
            log,
        ),
        &robustness(&|x| &x.k_scale),
    )?;
    // The deflection filter.
    png(
        "deflection_fig7_error.png",
        &chart(
            "Fig. 7: tracking error, JTF1 on the sensor against lqg-hi on the deflection filter",
            "time (s)",
            "error (Nm)",
            lin,
            lin,
        ),
        &r.deflection
            .traces
            .iter()
            .map(|(name, res)| {
                Series::new(
                    *name,
                    decimate(res.trace.iter().map(|t| (t.time_s, t.error_nm)), 5),
                )
            })
            .collect::<Vec<_>>(),
    )?;
    png(
        "deflection_stiffness.png",
        &chart(
            "Deflection filter, Fig. 7: max |e| against the plant's stiffness error",
            "plant k / configured k",
            "max |e| (Nm)",
            lin,
            lin,
        ),
        &[sweep_series(
            "lqg-hi, deflection filter",
            &r.deflection.stiffness,
            |p| p.max_abs_error_nm,
        )],
    )?;
    // Lost samples: J4 at every 4th sample, the design alone and with the fallback law.
    png(
        "lost_samples_j4.png",
        &chart(
            "arm-hold, every joint sees every 4th sample from 1 s, one period of delay: J4's tau_s",
            "time (s)",
            "tau_s (Nm)",
            lin,
            lin,
        ),
        &[
            Series::new(
                "the design alone",
                r.lost_samples
                    .j4_every_4th
                    .iter()
                    .filter(|t| t.1.is_finite())
                    .map(|t| (t.0, t.1))
                    .collect(),
            ),
            Series::new(
                "with the fallback law (shipped)",
                r.lost_samples
                    .j4_every_4th
                    .iter()
                    .map(|t| (t.0, t.2))
                    .collect(),
            ),
        ],
    )?;
    // Gain scheduling: J1's inertia and the design in force; its tau_l, fixed and scheduled.
    if let Some((_, fixed, scheduled)) = r.gain_schedule.runs.first() {
        png(
            "schedule_j1_inertia.png",
            &chart(
                "arm-sweep, J1: M_11(q) and the scheduled design's inertia",
                "time (s)",
                "link inertia (kg m^2)",
                lin,
                lin,
            ),
            &[
                Series::new(
                    "M_11(q)",
                    scheduled.j1_trace.iter().map(|t| (t.0, t.1)).collect(),
                ),
                Series::new(
                    "design in force",
                    scheduled
                        .j1_trace
                        .iter()
                        .filter(|t| t.2 > 0.0)
                        .map(|t| (t.0, t.2))
                        .collect(),
                ),
            ],
        )?;
        png(
            "schedule_j1_tau_l.png",
            &chart(
                "arm-sweep, J1: the user's true tau_l",
                "time (s)",
                "tau_l (Nm)",
                lin,
                lin,
            ),
            &[
                Series::new(
                    "fixed design (0.5 kg m^2)",
                    fixed.j1_trace.iter().map(|t| (t.0, t.3)).collect(),
                ),
                Series::new(
                    "scheduled",
                    scheduled.j1_trace.iter().map(|t| (t.0, t.3)).collect(),
                ),
            ],
        )?;
    }
    Ok(())
}

fn lost_samples_section(s: &mut String, study: &lossy::LostSamplesStudy) {
    let _ = writeln!(s, "## Lost samples and delay\n");
    let _ = writeln!(
        s,
        "`arm-hold` in real time, one period of loop delay on every joint, every joint \
         seeing only every k-th sensor sample from 1 s on; figures from 2 s to 5 s. The \
         design alone (gains for one period, the torque held k) against the \
         shipped agents, which fall back to a slower law (`q1` 50, the same filter and \
         static accuracy) while their samples come late and the gaps vary (with these \
         regular gaps they keep the design). Per joint: the worst 1 s \
         peak-to-peak `tau_s` and the mean true `tau_l` (the static transparency error); \
         *out of range* where `|tau_s|` reached the sensor's range (the run stops), \
         *limited* where the motor torque reached its limit.\n"
    );
    let _ = writeln!(
        s,
        "| k | design | J1 p2p / mean tau_l (Nm) | J2 | J3 | J4 |\n|---|---|---|---|---|---|"
    );
    let cell = |j: &lossy::LossyJoint| {
        let mut c = format!("{} / {}", f(j.worst_1s_p2p_nm, 2), f(j.mean_tau_l_nm, 2));
        if j.out_of_range_tick.is_some() {
            c.push_str(" out of range");
        }
        if j.torque_limited_steps > 0 {
            c.push_str(" limited");
        }
        c
    };
    for case in &study.cases {
        for (name, joints) in [
            ("design alone", &case.design_alone),
            ("with the fallback", &case.with_fallback),
        ] {
            let cells: Vec<String> = joints.iter().map(cell).collect();
            let _ = writeln!(s, "| {} | {name} | {} |", case.every, cells.join(" | "));
        }
    }
    // Against the no-loss run (the goal: every joint back at its no-loss error within
    // 1 s of the loss): how far the static error moved, and the rms's growth.
    if let Some(clean) = study.cases.iter().find(|c| c.every == 1) {
        let _ = writeln!(
            s,
            "\nAgainst no loss (every joint): the largest change of the mean `tau_l`, and \
             the largest ratio of the rms `tau_l`, with the design alone and with the \
             fallback:\n\n| k | alone: mean change (Nm) | alone: rms ratio | fallback: mean \
             change (Nm) | fallback: rms ratio |\n|---|---|---|---|---|"
        );
        let against = |run: &[lossy::LossyJoint]| {
            let pairs = || run.iter().zip(&clean.with_fallback);
            let mean_change = pairs()
                .map(|(l, c)| (l.mean_tau_l_nm - c.mean_tau_l_nm).abs())
                .fold(0.0, f64::max);
            let rms_ratio = pairs()
                .map(|(l, c)| l.rms_tau_l_nm / c.rms_tau_l_nm)
                .fold(0.0, f64::max);
            format!("{} | {}", f(mean_change, 2), f(rms_ratio, 2))
        };
        for case in study.cases.iter().filter(|c| c.every > 1) {
            let _ = writeln!(
                s,
                "| {} | {} | {} |",
                case.every,
                against(&case.design_alone),
                against(&case.with_fallback)
            );
        }
    }
    let _ = writeln!(s, "\n![J4](lost_samples_j4.png)\n");
}

fn schedule_section(s: &mut String, study: &studies::GainScheduleStudy) {
    let _ = writeln!(s, "## Gain scheduling on the pose\n");
    let _ = writeln!(
        s,
        "`arm-sweep`: the user swings every joint by 0.4-0.6 rad, so each joint's link \
         inertia `M_ii(q)` moves; the transparent exercise, 12 s, figures from 2 s. The \
         fixed designs (today's, J1 designed for 0.5 kg m^2) against `--gain-schedule` \
         (J1: 4 designs over 0.5-1.71 kg m^2, J2: 3 over 0.717-1.588; J3 and J4 have no \
         table). The user's rms true `tau_l` per joint, and what each schedule did:\n"
    );
    let _ = writeln!(
        s,
        "| case | design | J1 (Nm) | J2 (Nm) | J3 (Nm) | J4 (Nm) |\n|---|---|---|---|---|---|"
    );
    for (case, fixed, scheduled) in &study.runs {
        for (name, run) in [("fixed", fixed), ("scheduled", scheduled)] {
            let cells: Vec<String> = run.joints.iter().map(|j| f(j.rms_tau_l_nm, 3)).collect();
            let _ = writeln!(s, "| {case} | {name} | {} |", cells.join(" | "));
        }
    }
    if let Some((case, _, scheduled)) = study.runs.first() {
        let _ = writeln!(s, "\nThe schedules ({case}):\n");
        let _ = writeln!(
            s,
            "| joint | M_ii range (kg m^2) | designs put in force (kg m^2) | switches | torque-limited steps | faults |\n|---|---|---|---|---|---|"
        );
        for (j, run) in scheduled.joints.iter().enumerate() {
            let points: Vec<String> = run.points_used_kg_m2.iter().map(|p| f(*p, 3)).collect();
            let _ = writeln!(
                s,
                "| J{} | {:.3}-{:.3} | {} | {} | {} | {} |",
                j + 1,
                run.inertia_range_kg_m2.0,
                run.inertia_range_kg_m2.1,
                if points.is_empty() {
                    String::from("(no table)")
                } else {
                    points.join(", ")
                },
                run.switches,
                run.torque_limited_steps,
                if run.faults_latched.is_empty() {
                    String::from("none")
                } else {
                    run.faults_latched.join(", ")
                },
            );
        }
    }
    let _ = writeln!(
        s,
        "\n![J1 inertia](schedule_j1_inertia.png)\n![J1 tau_l](schedule_j1_tau_l.png)\n"
    );
}

fn f(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        String::from("diverged")
    }
}

fn opt_periods(p: Option<usize>, max: usize) -> String {
    match p {
        None => String::from("unstable at 0"),
        Some(p) if p >= max => format!(">= {max}"),
        Some(p) => p.to_string(),
    }
}

/// `report.md`.
pub fn markdown(r: &Report) -> String {
    let mut s = String::new();
    let id = &r.identification;
    let b = &r.beyond;
    let total: f64 = r.seconds.iter().map(|(_, t)| t).sum();
    let _ = writeln!(s, "# The paper reproduced, tuned and stretched\n");
    let _ = writeln!(
        s,
        "Generated by `exo-lab reproduce` in {total:.1} s of studies. Every figure below was \
         computed by this run: the real agent node (`joint-agent`) against the simulated \
         plant's node (`sim-plant`) on the in-memory driver, lockstep at 1 kHz, seed 1. \
         A design the agent refuses (unstable) is not run. Metrics skip \
         the first 2 s (the paper's transient); peak motor torque covers the whole run. \
         `metrics.json` holds the same figures.\n"
    );
    // Identification.
    let _ = writeln!(s, "## Identification (Fig. 5)\n");
    let _ = writeln!(
        s,
        "A {} Nm chirp from {} to {} Hz over {} s on the motor torque of the simulated rig \
         (free link, its friction and sensor noise W = 0.12 Nm^2), the response \
         `tau_s / tau_m` estimated from the samples (whole-record Y/U, smoothed over \
         +-0.1 Hz), the damping from the half-power bandwidth and `k` from the frequency, \
         with `J = Jm Jl / (Jm + Jl)` = {:.4} kg m^2. The same code runs on a recording: \
         `exo-lab identify --csv FILE` (columns `tau_m_nm`, `tau_s_nm`, `time_s`).\n",
        identification::STUDY_CHIRP.amplitude_nm,
        identification::STUDY_CHIRP.f0_hz,
        identification::STUDY_CHIRP.f1_hz,
        identification::STUDY_CHIRP.duration_s,
        id.truth.j_eff_kg_m2
    );
    let _ = writeln!(
        s,
        "| | identified | true plant | error |\n|---|---|---|---|"
    );
    let _ = writeln!(
        s,
        "| natural frequency (Hz) | {:.3} | {:.3} | {:+.2}% |",
        id.estimate.natural_frequency_hz, id.truth.natural_frequency_hz, id.frequency_error_pct
    );
    let _ = writeln!(
        s,
        "| damping c (Nm s/rad) | {:.2} | {:.2} | {:+.1}% |",
        id.estimate.c_nms_per_rad, id.truth.c_nms_per_rad, id.damping_error_pct
    );
    let _ = writeln!(
        s,
        "| stiffness k (Nm/rad) | {:.0} | {:.0} | {:+.2}% |",
        id.estimate.k_nm_per_rad, id.truth.k_nm_per_rad, id.stiffness_error_pct
    );
    let _ = writeln!(
        s,
        "| damping ratio | {:.4} | {:.4} | |\n\nPeak at {:.3} Hz, half-power width {:.3} Hz. \
         The paper: about 17 Hz, c = 11.8 Nm s/rad.\n\n![Bode](identification_bode.png)\n",
        id.estimate.damping_ratio,
        id.truth.damping_ratio,
        id.estimate.peak_frequency_hz,
        id.estimate.half_power_bandwidth_hz
    );
    // Fig. 7.
    let _ = writeln!(s, "## Fig. 7: the paper's simulation\n");
    let _ = writeln!(
        s,
        "`tau_s^D = 20 sin(0.4 pi t)` Nm, the link moved along `20 sin(2 pi t)` deg, no \
         friction, gravity or noise. Exact states feed the law the plant's true `tau_s`, \
         `tau_s'` and lumped disturbance; estimated states come from the Kalman filter. \
         The paper reports `|e| <= 0.3 Nm` for JTF1 and larger errors for JTF2 and JTF3. \
         `lqg-hi` is the improved design (section Beyond the paper).\n"
    );
    let _ = writeln!(
        s,
        "| law | states | max abs e (Nm) | rms e (Nm) | peak tau_m (Nm) | rms tau_m (Nm) |\n|---|---|---|---|---|---|"
    );
    for (law, ee) in &r.fig7.laws {
        for (name, m) in [("exact", &ee.exact), ("estimated", &ee.estimated)] {
            let _ = writeln!(
                s,
                "| {} | {name} | {} | {} | {:.1} | {:.1} |",
                law.name(),
                f(m.max_abs_error_nm, 3),
                f(m.rms_error_nm, 3),
                m.peak_motor_torque_nm,
                m.rms_motor_torque_nm
            );
        }
    }
    let _ = writeln!(
        s,
        "\n![Fig. 7 exact](fig7_error_exact.png)\n![Fig. 7 estimated](fig7_error_estimated.png)\n"
    );
    // Fig. 8.
    let _ = writeln!(s, "## Fig. 8: the experiment-like scenario\n");
    let p = studies::FIG8_PAPER;
    let _ = writeln!(
        s,
        "Vertical axis, law (5) with the identified friction model (the plant's friction \
         is 10% stronger plus 2 Nm s/rad viscous, so the model is not exact), sensor noise, \
         a person moving the handle over +-60 deg through a compliant grip. The paper: \
         error within +-{} Nm, `tau_l^` within +-{} Nm of the handle's force sensor, \
         `tau_m` within +-{} Nm (the paper's figures).\n",
        p.error_band_nm, p.tau_l_estimate_band_nm, p.motor_torque_band_nm
    );
    let _ = writeln!(
        s,
        "| law | max abs e (Nm) | rms e (Nm) | max abs tau_l^ error (Nm) | rms tau_l^ error (Nm) | peak tau_m (Nm) |\n|---|---|---|---|---|---|"
    );
    for (law, m) in &r.fig8.laws {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.1} |",
            law.name(),
            f(m.max_abs_error_nm, 3),
            f(m.rms_error_nm, 3),
            f(m.max_abs_tau_l_estimate_error_nm, 2),
            f(m.rms_tau_l_estimate_error_nm, 2),
            m.peak_motor_torque_nm
        );
    }
    let _ = writeln!(
        s,
        "| paper (quoted) | +-{} | | +-{} (vs its force sensor) | | +-{} |\n",
        p.error_band_nm, p.tau_l_estimate_band_nm, p.motor_torque_band_nm
    );
    let _ = writeln!(
        s,
        "![tau_s](fig8_tau_s.png)\n![tau_l](fig8_tau_l.png)\n![error](fig8_error.png)\n![tau_m](fig8_tau_m.png)\n"
    );
    // Tuning.
    let tu = &r.tuning;
    let _ = writeln!(s, "## Tuning: the paper's three claims\n");
    let _ = writeln!(
        s,
        "**Larger q1: smaller error** (Fig. 7, q2 = 0.1, discrete design at 1 kHz).\n"
    );
    let _ = writeln!(
        s,
        "| q1 | max abs e exact (Nm) | max abs e estimated (Nm) | peak tau_m (Nm) | rms tau_m (Nm) |\n|---|---|---|---|---|"
    );
    for (a, e) in tu.q1_exact.iter().zip(&tu.q1_estimated) {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.1} |",
            a.value,
            f(a.max_abs_error_nm, 3),
            f(e.max_abs_error_nm, 3),
            e.peak_motor_torque_nm,
            e.rms_motor_torque_nm
        );
    }
    let _ = writeln!(
        s,
        "\n![q1](tuning_q1.png)\n![effort](tuning_q1_effort.png)\n"
    );
    let _ = writeln!(
        s,
        "**Larger q2/q1: more stability** (q1 = 500, Fig. 7 estimated): the closed loop's \
         smallest damping ratio and its delay margin, with the error it costs.\n"
    );
    let _ = writeln!(
        s,
        "| q2/q1 | min damping ratio | spectral radius | delay margin (periods) | max abs e (Nm) | rms tau_m (Nm) |\n|---|---|---|---|---|---|"
    );
    for p in &tu.q2_over_q1 {
        let dm = extra(p, "delay_margin_periods");
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.4} | {} | {} | {:.1} |",
            p.value,
            extra(p, "closed_loop_min_damping_ratio"),
            extra(p, "closed_loop_radius"),
            if dm < 0.0 {
                String::from("unstable")
            } else {
                format!("{dm:.0}")
            },
            f(p.max_abs_error_nm, 3),
            p.rms_motor_torque_nm
        );
    }
    let _ = writeln!(s, "\n![q2/q1](tuning_q2_over_q1.png)\n");
    let _ = writeln!(
        s,
        "**Larger V/W: faster but noisier estimates** (Fig. 8, q1 = 500, q2 = 0.1): the \
         observer's slowest time constant, the rms error of `tau_s^` against the true \
         `tau_s` (the noise the estimate passes on) and of `tau_l^`.\n"
    );
    let _ = writeln!(
        s,
        "| V/W | observer time constant (ms) | rms tau_s^ error (Nm) | rms tau_l^ error (Nm) | max abs e (Nm) | peak tau_m (Nm) |\n|---|---|---|---|---|---|"
    );
    for p in &tu.v_over_w {
        let _ = writeln!(
            s,
            "| {:.0} | {:.1} | {:.3} | {:.3} | {} | {:.1} |",
            p.value,
            extra(p, "observer_time_constant_ms"),
            extra(p, "rms_tau_s_estimate_error_nm"),
            extra(p, "rms_tau_l_estimate_error_nm"),
            f(p.max_abs_error_nm, 3),
            p.peak_motor_torque_nm
        );
    }
    let _ = writeln!(s, "\n![V/W](tuning_v_over_w.png)\n");
    // Delay.
    let _ = writeln!(s, "## Delay margin\n");
    let _ = writeln!(
        s,
        "The largest pure transport delay between the sensor sample and the applied torque \
         for which the sampled loop (plant, Kalman filter, law, in-flight commands) stays \
         stable, from the eigenvalues of its one-period map; then the tracking error with \
         that delay injected in the lockstep runs. Across compute nodes the delay is the \
         network round trip: at 1 kHz a 1 ms round trip is one period. The loop is \
         analysed against both extremes of the environment: the free link the design \
         assumes and a clamped link (a stiff grip or a prescribed motion, as in Fig. 7), \
         whose torque the observer lumps into its disturbance estimate; the margin is the \
         smaller of the two.\n"
    );
    let _ = writeln!(
        s,
        "| law | margin (periods) | margin (ms at 1 kHz) | free / clamped link | exact-state margin | radius at 0/1/2/3/4, free link | clamped link | Fig. 7 max abs e at 0/1/2/3 | Fig. 8 max abs e at 0/1/2/3 |\n|---|---|---|---|---|---|---|---|---|"
    );
    let join = |v: &[f64], d: usize| v.iter().map(|x| f(*x, d)).collect::<Vec<_>>().join(" / ");
    for d in &r.delay {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} / {} | {} | {} | {} | {} | {} |",
            d.law,
            opt_periods(d.periods, 20),
            d.ms.map_or(String::from("-"), |m| format!("{m:.0}")),
            opt_periods(d.free_link_periods, 20),
            opt_periods(d.clamped_link_periods, 20),
            opt_periods(d.exact_periods, 20),
            join(&d.radius_by_delay_free, 3),
            join(&d.radius_by_delay_clamped, 3),
            join(&d.fig7_max_error_by_delay_nm, 2),
            join(&d.fig8_max_error_by_delay_nm, 2)
        );
    }
    let _ = writeln!(
        s,
        "\n![delay fig7](delay_fig7.png)\n![delay fig8](delay_fig8.png)\n"
    );
    // Robustness.
    let _ = writeln!(s, "## Robustness to plant mismatch (Fig. 8)\n");
    let _ = writeln!(
        s,
        "The plant's link inertia and stiffness scaled against what the controller was \
         designed for; the spectral radius is of the nominal free-link loop with the \
         mismatched plant.\n"
    );
    for x in &r.robustness {
        let _ = writeln!(
            s,
            "**{}**\n\n| mismatch | max abs e (Nm) | rms e (Nm) | peak tau_m (Nm) | radius |\n|---|---|---|---|---|",
            x.law
        );
        for (label, pts) in [("Jl x", &x.jl_scale), ("k x", &x.k_scale)] {
            for p in pts {
                let _ = writeln!(
                    s,
                    "| {label}{} | {} | {} | {:.1} | {:.4} |",
                    p.value,
                    if p.diverged {
                        String::from("diverged")
                    } else {
                        f(p.max_abs_error_nm, 3)
                    },
                    if p.diverged {
                        String::from("-")
                    } else {
                        f(p.rms_error_nm, 3)
                    },
                    p.peak_motor_torque_nm,
                    extra(p, "closed_loop_radius")
                );
            }
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "![Jl](robustness_jl.png)\n![k](robustness_k.png)\n");
    // Beyond.
    let _ = writeln!(s, "## Beyond the paper\n");
    let _ = writeln!(
        s,
        "**What `|e| <= {}` Nm on Fig. 7 takes.** The paper's continuous gains applied at \
         1 kHz give {} Nm with exact states ({} Nm estimated); the discrete design for \
         1 kHz with the same weights gives {} Nm. So the stated gains do not reach the \
         claim on this model. With exact states, q1 >= {} (q2 = 0.1) does; with estimated \
         states {}. The paper's setpoint-derivative variant (`jtf1-rate`) with its weights \
         gives {} Nm with exact states.\n",
        b.paper_claim_nm,
        f(b.paper_gains_fig7_exact_nm, 3),
        f(b.paper_gains_fig7_estimated_nm, 3),
        f(b.discrete_fig7_exact_nm, 3),
        b.q1_for_claim_exact
            .map_or(String::from("(none up to 1e5)"), |q| format!("{q:.0}")),
        b.q1_for_claim_estimated
            .map_or(String::from("no q1 up to 1e5 gets there"), |q| format!(
                "q1 >= {q:.0} does"
            )),
        f(b.jtf1_rate_fig7_exact_nm, 3),
    );
    let im = &b.improved;
    let _ = writeln!(
        s,
        "**The improved design, `lqg-hi`** (`[actuators.ag1.lqg_hi_tuning]`: q1 = {}, q2 = {}, \
         V = {}; the agent runs it with `--law lqg-hi` or `law = \"lqg-hi\"` in a joint's \
         configuration). Goals: at least 2x smaller max error than JTF1 on Fig. 7 and \
         Fig. 8 at 1 kHz, at most 10% more peak motor torque, stable with one period of \
         transport delay.\n",
        im.q1, im.q2, im.v
    );
    let yes = |b: bool| if b { "**met**" } else { "**not met**" };
    let _ = writeln!(
        s,
        "| | JTF1 | lqg-hi | factor / ratio | goal |\n|---|---|---|---|---|\n\
         | Fig. 7 max abs e, estimated (Nm) | {} | {} | {:.2}x | {} |\n\
         | Fig. 7 max abs e, exact (Nm) | {} | {} | {:.2}x | (paper's condition) |\n\
         | Fig. 8 max abs e (Nm) | {} | {} | {:.2}x | {} |\n\
         | peak tau_m Fig. 7 / Fig. 8 | | | {:.3} / {:.3} | {} |\n\
         | delay margin (periods) | | {} | | {} |\n",
        f(b.jtf1_fig7_estimated_nm, 3),
        f(im.fig7_max_error_nm, 3),
        im.fig7_factor,
        yes(b.goal_fig7_factor_2),
        f(b.jtf1_fig7_exact_nm, 3),
        f(b.improved_fig7_exact_nm, 3),
        b.jtf1_fig7_exact_nm / b.improved_fig7_exact_nm,
        f(b.jtf1_fig8_nm, 3),
        f(im.fig8_max_error_nm, 3),
        im.fig8_factor,
        yes(b.goal_fig8_factor_2),
        im.fig7_peak_ratio,
        im.fig8_peak_ratio,
        yes(b.goal_peak_within_10pct),
        opt_periods(im.delay_margin_periods, 20),
        yes(b.goal_stable_with_one_period_delay),
    );
    let _ = writeln!(
        s,
        "The search behind it: every combination of q1 in {:?}, q2 in {:?}, V in {:?} \
         (JTF1's structure, discrete design, estimated states), ranked by the geometric \
         mean of its Fig. 7 and Fig. 8 factors among those within the budgets: at most 10% more peak \
         motor torque, and a delay margin of at least {} periods in both environments \
         (one more than the goal: with a margin of exactly one, a stiffly held link and a \
         1 ms delay leave a spectral radius near 1, a barely damped ring). Best ten:\n",
        studies::SEARCH_Q1,
        studies::SEARCH_Q2,
        studies::SEARCH_V,
        studies::SEARCH_MARGIN_PERIODS
    );
    let _ = writeln!(
        s,
        "| q1 | q2 | V | Fig. 7 factor | Fig. 8 factor | peak ratio 7 / 8 | delay margin | within budgets |\n|---|---|---|---|---|---|---|---|"
    );
    for c in b.search.iter().take(10) {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.2} | {:.2} | {:.3} / {:.3} | {} | {} |",
            c.q1,
            c.q2,
            c.v,
            c.fig7_factor,
            c.fig8_factor,
            c.fig7_peak_ratio,
            c.fig8_peak_ratio,
            opt_periods(c.delay_margin_periods, 20),
            if c.feasible { "yes" } else { "no" }
        );
    }
    let best8 = b
        .search
        .iter()
        .filter(|c| c.feasible)
        .map(|c| c.fig8_factor)
        .fold(0.0, f64::max);
    let _ = writeln!(
        s,
        "\nThe best Fig. 8 factor of any design within the budgets is {best8:.2}x. With \
         exact states Fig. 8 gives {} Nm for JTF1, {} Nm for `lqg-hi` and {} Nm for \
         JTF1's structure at q1 = {} (q2 = 0.1, {:.1}x better than JTF1), so what stops a \
         2x gain on Fig. 8 is the estimate, not the law: the torque sensor's noise \
         (W = 0.12 Nm^2 per sample, 0.35 Nm rms) has to be filtered, and the disturbance \
         estimate then lags the person's torque. What would get there: a second \
         measurement of the link side. The link encoder's angle, twice differentiated \
         inside the filter, sees the link-side disturbance with {:.0}x the torque sensor's \
         signal-to-noise ratio (quantisation against sensor noise, through `1/Jl` and \
         `k/Jl`), but it needs the link inertia, which changes with the arm's pose; or a \
         quieter torque sensor.\n",
        f(b.jtf1_fig8_exact_nm, 3),
        f(b.improved_fig8_exact_nm, 3),
        f(b.high_q1_fig8_exact_nm, 3),
        studies::HIGH_Q1,
        b.jtf1_fig8_nm / b.high_q1_fig8_exact_nm,
        b.link_encoder_snr_gain
    );
    let _ = writeln!(
        s,
        "## The paper's three ways to set the joint torque (section III)\n"
    );
    let _ = writeln!(
        s,
        "On Fig. 8 (JTF1, estimated states), the desired interaction torque `tau_l^D` (the \
         paper's sine) set three ways: `simple` `tau_s^D = tau_l^D + tau_g`; \
         `acceleration` `tau_s^D = tau_l^D + tau_g - Jl thl''` with `thl''` from the \
         quantised link encoder through a {} Hz tracking filter and the rig's Jl; \
         `interaction-loop` `tau_s^D = tau_l^D + tau_g + k (tau_l^D - tau_l)` on the \
         simulated handle force sensor ({} Nm rms noise, ASSUMED). The figure that \
         matters is the interaction error `tau_l - tau_l^D`, what the user feels against \
         what the exercise asks.\n",
        joint_agent::shaping::DEFAULT_BANDWIDTH_HZ,
        crate::study::HANDLE_SENSOR_NOISE_NM
    );
    let _ = writeln!(
        s,
        "| setpoint law | max abs tau_l - tau_l^D (Nm) | rms (Nm) | max abs tau_s - tau_s^D (Nm) | peak tau_m (Nm) |\n|---|---|---|---|---|"
    );
    for w in &r.three_ways {
        let m = &w.metrics;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.1} |",
            w.shaping,
            f(m.max_abs_interaction_error_nm, 3),
            f(m.rms_interaction_error_nm, 3),
            f(m.max_abs_error_nm, 3),
            m.peak_motor_torque_nm
        );
    }
    let full = r
        .three_ways
        .iter()
        .find(|w| w.shaping.starts_with("acceleration"))
        .map(|w| w.metrics);
    if let Some(m) = full
        && (m.diverged || m.max_abs_interaction_error_nm > 10.0)
    {
        let _ = writeln!(
            s,
            "\nWith the full link inertia the acceleration law does not hold, and this is \
             physics, not tuning: cancelling `Jl thl''` with an estimate that lags (any \
             filter that makes an acceleration out of an encoder does) leaves \
             `Jl (1 - H(s)) s^2`, which for a tracking filter of bandwidth w is about \
             `(3 Jl / w) s^3` at low frequency: a negative damping growing with \
             frequency, which beats the grip's damping above a few Hz. A fraction of \
             `Jl` (a tenth here) keeps the loop stable and buys a little; the outer \
             interaction loop on a force sensor buys far more. The paper gives no \
             figure for either refinement."
        );
    }
    let _ = writeln!(s);
    let _ = writeln!(s, "## The arm's transparency\n");
    let _ = writeln!(
        s,
        "What the user feels on the arm against what the exercise asks: the rms of the \
         true `tau_l - tau_l^D` from 2 s on (lockstep, 6 s), each joint, with today's \
         designs (the sensor alone, the LQ set-point gain), with the set-point gain scaled \
         for a unit static ratio (`--setpoint-gain unit-static`, the rig's sensors), and \
         with that gain and the deflection filter on every joint (a link encoder, \
         ASSUMED). J3's actuator is ASSUMED. The exercise asks nothing of the held arm, \
         so there the error is the rms `tau_l`; on arm-wall J4's wall pushes back, and \
         the rms `tau_l` (in brackets) is mostly the user's push against it. The factor \
         is today's error over each design's.\n"
    );
    let _ = writeln!(
        s,
        "| scenario | design | J1 (Nm) | J2 (Nm) | J3 (Nm) | J4 (Nm) |\n|---|---|---|---|---|---|"
    );
    let runs = &r.transparency.runs;
    for (scenario, name, joints) in runs {
        let today = runs
            .iter()
            .find(|(s, n, _)| s == scenario && *n == studies::TRANSPARENCY_DESIGNS[0])
            .map(|(_, _, j)| j);
        let cells: Vec<String> = joints
            .iter()
            .enumerate()
            .map(|(i, j)| {
                let factor = today
                    .and_then(|t| t.get(i))
                    .map(|t| format!(", {:.2}x", t.rms_error_nm / j.rms_error_nm))
                    .unwrap_or_default();
                let tau_l = if (j.rms_tau_l_nm - j.rms_error_nm).abs() > 1e-3 {
                    format!(" [{}]", f(j.rms_tau_l_nm, 3))
                } else {
                    String::new()
                };
                format!("{}{tau_l}{factor}", f(j.rms_error_nm, 3))
            })
            .collect();
        let _ = writeln!(s, "| {scenario} | {name} | {} |", cells.join(" | "));
    }
    let _ = writeln!(s);
    schedule_section(&mut s, &r.gain_schedule);
    lost_samples_section(&mut s, &r.lost_samples);
    let d = &r.deflection;
    let _ = writeln!(s, "## The deflection filter: the encoders read tau_s too\n");
    let _ = writeln!(
        s,
        "The joint's torque sensor is its spring, so the motor and link encoders read the \
         same `tau_s` as `k (theta_l - theta_m)`, with their quantisation as the noise. \
         The filter takes the variance-weighted mean of the two readings \
         (`--filter deflection`; docs/control.md). The motor encoder is the paper's; the \
         link encoder is **ASSUMED** (the paper names none; by default the motor \
         encoder's resolution at the output). `lqg-hi` weights with its deflection `V`, \
         estimated states:\n"
    );
    let _ = writeln!(
        s,
        "| design | Fig. 7 max abs e (Nm) | Fig. 8 max abs e (Nm) | peak tau_m Fig. 7 / Fig. 8 (Nm) |\n|---|---|---|---|"
    );
    for c in &d.cases {
        let _ = writeln!(
            s,
            "| {} (`{}`, filter `{}`, delay {}) | {} | {} | {:.1} / {:.1} |",
            c.name,
            c.law,
            c.filter,
            c.delay_periods,
            f(c.fig7.max_abs_error_nm, 3),
            f(c.fig8.max_abs_error_nm, 3),
            c.fig7.peak_motor_torque_nm,
            c.fig8.peak_motor_torque_nm
        );
    }
    let _ = writeln!(
        s,
        "\nAgainst the paper's JTF1: **{:.2}x** on Fig. 7 and **{:.2}x** on Fig. 8, peak \
         motor torque x{:.3} and x{:.3}, delay margins (free, clamped link) {}.\n",
        d.fig7_factor,
        d.fig8_factor,
        d.fig7_peak_ratio,
        d.fig8_peak_ratio,
        d.delay_margins_periods
            .map_or(String::from("none"), |[a, b]| format!(
                "{a} and {b} periods"
            )),
    );
    let _ = writeln!(
        s,
        "**The stiffness.** The deflection is read through the agent's `k`, so an error \
         in it biases the estimate by that fraction of `tau_s` (Fig. 7, plant stiffness \
         scaled, `deflection_stiffness.png`):\n"
    );
    let _ = writeln!(s, "| plant k / configured k | max abs e (Nm) |\n|---|---|");
    for p in &d.stiffness {
        let _ = writeln!(s, "| {} | {} |", p.value, f(p.max_abs_error_nm, 3));
    }
    let id = &d.identification;
    let _ = writeln!(
        s,
        "\nIdentified from the sensor and the encoders as the rig would (5 s of Fig. 8's \
         plant driven by a sine, the least-squares slope of the sensor on the deflection) \
         on a plant x{}: {:.1} against {:.1} Nm/rad ({:+.3} %); Fig. 7 {} Nm with the \
         configured `k`, {} Nm with the identified one.\n",
        id.k_scale,
        id.k_identified_nm_per_rad,
        id.k_true_nm_per_rad,
        id.error_pct,
        f(id.fig7_configured_k.max_abs_error_nm, 3),
        f(id.fig7_identified_k.max_abs_error_nm, 3),
    );
    let _ = writeln!(
        s,
        "**The link encoder (ASSUMED)**, Fig. 8:\n\n| counts/rev | deflection weight | max abs e (Nm) |\n|---|---|---|"
    );
    for p in &d.link_encoder {
        match (&p.fig8, p.deflection_weight, &p.refused) {
            (Some(m), Some(w), _) => {
                let _ = writeln!(
                    s,
                    "| {} | {:.4} | {} |",
                    p.counts_per_rev,
                    w,
                    f(m.max_abs_error_nm, 3)
                );
            }
            (_, _, refused) => {
                let _ = writeln!(
                    s,
                    "| {} | refused: {} | |",
                    p.counts_per_rev,
                    refused.as_deref().unwrap_or("")
                );
            }
        }
    }
    let _ = writeln!(
        s,
        "\n**What each reading adds to the estimate** (`joint_agent::sensor_value`): the \
         steady-state spread (a-posteriori standard deviation) of the torque estimate, \
         AG1 on the rig's link with the rig's per-sample noise, for the agent's filter \
         (the tuning's `V` as its design reads it, `V T` per sample) and for a faster one \
         (that `V` per sample). With an encoder the joint is modelled whole, the motor \
         side's own disturbance a random walk beside the link side's, so the motor \
         encoder reads the motor side's dynamics under the commanded torque. What the \
         friction model leaves on the motor side is not measured (ASSUMED, shown over a \
         span):\n"
    );
    let _ = writeln!(
        s,
        "| readings | motor-side V (Nm^2/s) | tau_s, the agent's filter (Nm) | tau_s, V per sample (Nm) |\n|---|---|---|---|"
    );
    for p in &d.sensor_value {
        let with_encoder = p.motor_counts_per_rev.is_some() || p.link_counts_per_rev.is_some();
        let ratio = |x: f64, alone: f64| {
            if with_encoder {
                format!(" ({:.2}x)", alone / x)
            } else {
                String::new()
            }
        };
        let _ = writeln!(
            s,
            "| {} | {} | {:.4}{} | {:.4}{} |",
            p.sensors,
            p.motor_disturbance_nm2_per_s,
            p.agent_filter.tau_s_nm,
            ratio(p.agent_filter.tau_s_nm, p.alone_agent_filter.tau_s_nm),
            p.per_sample_v.tau_s_nm,
            ratio(p.per_sample_v.tau_s_nm, p.alone_per_sample_v.tau_s_nm),
        );
    }
    let _ = writeln!(
        s,
        "\nThe factor is against the torque sensor alone under the same disturbances.\n"
    );
    let _ = writeln!(s);
    s
}

/// Runs everything and writes `report.md`, `metrics.json` and the plots into `dir`.
pub fn write(
    config: &SystemConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&str),
) -> anyhow::Result<Report> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let report = run_all(config, progress)?;
    plots(&report, dir)?;
    progress("plots: written");
    let m = metrics(&report);
    let path = dir.join("metrics.json");
    std::fs::write(&path, serde_json::to_string_pretty(&m)?)
        .with_context(|| format!("writing {}", path.display()))?;
    let path = dir.join("report.md");
    std::fs::write(&path, markdown(&report))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}
