//! `exo-lab soak --runs N --load K`: the multi-process test families (the `processes`
//! group of `.config/nextest.toml`) run N times with K busy loops beside them; prints
//! the pass rate of every test (`rehabexos_tests::soak`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use anyhow::{Context, bail};
use rehabexos_tests::soak::{SoakTally, processes_filter};

#[derive(Debug, clap::Args)]
pub struct SoakArgs {
    /// How many times to run the tests.
    #[arg(long, default_value_t = 10)]
    runs: u32,
    /// Busy loops (one process each, spinning) beside the tests.
    #[arg(long, default_value_t = 2)]
    load: u32,
    /// A nextest filter instead of the processes group's (e.g. 'binary(faults)').
    #[arg(long, value_name = "EXPR")]
    filter: Option<String>,
    /// Write the tally as JSON here, after every run.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Go on from the tally in `--json` (the runs add up; the load must be the same).
    #[arg(long, requires = "json")]
    resume: bool,
    /// Where the whole output of each run with a failure is kept, as `run-N.log`.
    #[arg(long, value_name = "DIR", default_value = "target/soak")]
    logs: PathBuf,
}

/// Busy loops that end with the soak (killed on drop).
struct Load(Vec<Child>);

impl Drop for Load {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

pub fn soak(args: &SoakArgs) -> anyhow::Result<()> {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let filter = match &args.filter {
        Some(filter) => filter.clone(),
        None => {
            let path = workspace.join(".config/nextest.toml");
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            processes_filter(&text).map_err(anyhow::Error::msg)?
        }
    };
    // Built once before the load starts (the tests and the binaries they start, as
    // `procs::try_binary` builds them), so the runs measure the tests, not the build.
    for step in [
        &["nextest", "run", "--workspace", "--no-run"][..],
        &["build", "--workspace", "--bins", "--tests"][..],
    ] {
        let build = Command::new("cargo")
            .args(step)
            .current_dir(&workspace)
            .status()
            .with_context(|| format!("running cargo {}", step.join(" ")))?;
        if !build.success() {
            bail!("cargo {} failed ({build})", step.join(" "));
        }
    }
    let mut load = Load(Vec::new());
    for _ in 0..args.load {
        load.0.push(
            Command::new("sh")
                .args(["-c", "while :; do :; done"])
                .stdout(Stdio::null())
                .spawn()
                .context("starting a busy loop")?,
        );
    }
    let mut tally = match (&args.json, args.resume) {
        (Some(path), true) if path.exists() => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let tally: SoakTally = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a soak tally", path.display()))?;
            if tally.load != args.load {
                bail!(
                    "{} was soaked at load {}, not {}: resume it at its own load",
                    path.display(),
                    tally.load,
                    args.load
                );
            }
            tally
        }
        _ => SoakTally {
            load: args.load,
            ..SoakTally::default()
        },
    };
    let logs = workspace.join(&args.logs);
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let first = tally.runs + 1;
    for run in first..first + args.runs {
        let started = Instant::now();
        // Each run's temporary files (the tests' traces, the agents' black boxes) in a
        // directory of its own: kept beside the log of a run with a failure, removed
        // otherwise, so fifty runs do not fill the disk.
        let steal_before = rehabexos_tests::freeze::total_steal();
        let tmp = logs.join(format!("run-{run}-tmp"));
        std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let out = Command::new("cargo")
            .args([
                "nextest",
                "run",
                "--workspace",
                "--no-fail-fast",
                "-E",
                &filter,
            ])
            // Binaries the tests start are the ones just built.
            .env("REHABEXOS_NO_BUILD", "1")
            .env("TMPDIR", &tmp)
            .current_dir(&workspace)
            .output()
            .context("running cargo nextest")?;
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let failed_now = tally.book(&text);
        let steal = steal_before
            .zip(rehabexos_tests::freeze::total_steal())
            .map(|(before, after)| after.saturating_sub(before).as_secs_f64());
        if let Some(steal) = steal {
            tally.steal_s.push(steal);
        }
        if !failed_now.is_empty() || !out.status.success() {
            let path = logs.join(format!("run-{run}.log"));
            std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
            eprintln!(
                "[soak] run {run} failed {failed_now:?}: {} and {}",
                path.display(),
                tmp.display()
            );
        } else {
            std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
        }
        let failed: Vec<&String> = tally
            .tests
            .iter()
            .filter(|(_, (_, f))| *f > 0)
            .map(|(name, _)| name)
            .collect();
        eprintln!(
            "[soak] run {run}/{}: {:.0} s, {} tests, the host's steal {}, failed so far: \
             {failed:?}",
            first + args.runs - 1,
            started.elapsed().as_secs_f64(),
            tally.tests.len(),
            steal.map_or_else(|| String::from("unknown"), |s| format!("{s:.2} s"))
        );
        if let Some(path) = &args.json {
            std::fs::write(path, serde_json::to_string_pretty(&tally)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
    }
    drop(load);
    print!("{}", tally.table());
    Ok(())
}
