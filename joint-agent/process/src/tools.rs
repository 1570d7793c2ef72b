//! The operator's clients of `joint-agent`: `tune` (retune a running agent), `dump` (ask
//! it for a black-box dump now) and `blackbox show` (print a black-box file). One Zenoh
//! query each, as a client of the hub, printing the JSON answer.

use std::time::Duration;

use anyhow::{Context, anyhow, bail};
use clap::Subcommand;
use joint_agent::blackbox;
use protocol::TuneRequest;
use protocol::status::agent::{DumpOutcome, TuneReply};
use zenoh::Wait;
use zenoh_driver::Role;

#[derive(Debug, clap::Args)]
pub struct DumpArgs {
    /// The joint whose agent to ask.
    #[arg(long)]
    joint: protocol::JointId,
    /// How long to wait for the agent's answer.
    #[arg(long, value_name = "MS", default_value_t = 10000)]
    timeout_ms: u64,
    #[command(flatten)]
    zenoh: zenoh_driver::ZenohArgs,
}

#[derive(Debug, Subcommand)]
pub enum BlackboxCommand {
    /// Print a black-box file (docs/blackbox.md): its header, or every record.
    Show {
        file: std::path::PathBuf,
        /// `header` (JSON), `csv` (one row per record) or `json` (header and records).
        #[arg(long, default_value = "header", value_parser = ["header", "csv", "json"])]
        format: String,
    },
    /// Replay a black-box file through the agent's core and check record == replay bit
    /// for bit (exit status 1 and the first divergence otherwise).
    Replay {
        /// The `.rxbb` file.
        file: std::path::PathBuf,
    },
}

#[derive(Debug, clap::Args)]
pub struct TuneArgs {
    /// The joint whose agent to retune.
    #[arg(long)]
    joint: protocol::JointId,
    /// New LQ weight on (tau_s - tau_s^D)^2.
    #[arg(long, allow_hyphen_values = true)]
    q1: Option<f64>,
    /// New LQ weight on tau_s'^2.
    #[arg(long, allow_hyphen_values = true)]
    q2: Option<f64>,
    /// New V/W (the observer's bandwidth knob, 1/s; W stays the sensor's).
    #[arg(long = "v-over-w", allow_hyphen_values = true)]
    v_over_w: Option<f64>,
    /// How long to wait for the agent's answer.
    #[arg(long, value_name = "MS", default_value_t = 5000)]
    timeout_ms: u64,
    #[command(flatten)]
    zenoh: zenoh_driver::ZenohArgs,
}

/// `joint-agent tune`: sends one TuneRequest and prints the agent's answer.
pub fn tune(args: &TuneArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let request = TuneRequest {
        seq: 1,
        timestamp_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        joint: args.joint,
        q1: args.q1,
        q2: args.q2,
        v_over_w: args.v_over_w,
    };
    if !request.changes_anything() {
        bail!("nothing to change: give --q1, --q2 or --v-over-w");
    }
    // The same checks the agent makes, so a typo fails here, naming the flag.
    let bytes = protocol::encode(&request).context("the request")?;
    let key = keys.tune(args.joint);
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let timeout = Duration::from_millis(args.timeout_ms);
    let answer = zenoh_driver::session::ask_json(
        &session,
        &key,
        Some(&bytes),
        timeout,
        Duration::from_millis(3000),
        "agent",
    );
    let _ = session.close().wait();
    let answer = answer.map_err(|e| match e {
        zenoh_driver::session::AskError::NoAnswer { .. } => anyhow!(
            "{e}: is `joint-agent run --joint {}` running, with the same --prefix and endpoints?",
            args.joint
        ),
        e => e.into(),
    })?;
    println!("{answer}");
    let reply: TuneReply = serde_json::from_value(answer)
        .context("the agent's answer is not a tune reply (is its version the same?)")?;
    if reply.accepted {
        Ok(())
    } else {
        bail!(
            "retune refused: {}",
            reply.reason.as_deref().unwrap_or("no reason given")
        )
    }
}

/// `joint-agent dump`: asks a running agent for a black-box dump.
pub fn dump(args: &DumpArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let key = keys.blackbox(args.joint);
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let answer = zenoh_driver::session::ask_json(
        &session,
        &key,
        None,
        Duration::from_millis(args.timeout_ms),
        Duration::from_millis(3000),
        "agent",
    );
    let _ = session.close().wait();
    let answer = answer.map_err(|e| match e {
        zenoh_driver::session::AskError::NoAnswer { .. } => anyhow!(
            "{e}: is `joint-agent run --joint {}` running (with its black box on), with the same --prefix and endpoints?",
            args.joint
        ),
        e => e.into(),
    })?;
    println!("{answer}");
    let outcome: DumpOutcome = serde_json::from_value(answer)
        .context("the agent's answer is not a dump outcome (is its version the same?)")?;
    match outcome.error() {
        Some(error) => bail!("dump failed: {error}"),
        None => Ok(()),
    }
}

/// `joint-agent blackbox show`.
pub fn show(file: &std::path::Path, format: &str) -> anyhow::Result<()> {
    let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let decoded =
        blackbox::format::decode(&bytes).with_context(|| format!("decoding {}", file.display()))?;
    match format {
        "csv" => print!("{}", blackbox::show::csv(&decoded)),
        "json" => println!("{}", blackbox::show::json(&decoded)),
        _ => println!(
            "{}",
            serde_json::to_string_pretty(&blackbox::show::header_json(&decoded))?
        ),
    }
    Ok(())
}
