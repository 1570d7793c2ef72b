//! `exo-lab relay`: the fault-injecting TCP relay ([`rehabexos_tests::relay`]) as a
//! process, so a test can run it inside a network namespace. It prints one line,
//! `relay: listening on ADDR`, then reads control lines on stdin (`delay_ms=5
//! jitter_ms=1 loss=0.01 stall_ms=200 partitioned=1`, `clear`, `close`, `stats`) and
//! answers each with one JSON line on stdout; it exits when stdin closes.

use std::io::BufRead;
use std::net::SocketAddr;

use anyhow::{Context, anyhow};
use rehabexos_tests::relay::{ControlReply, Relay, parse_control};

#[derive(Debug, clap::Args)]
pub struct RelayArgs {
    /// Address to listen on, e.g. 127.0.0.1:0 (any free port).
    #[arg(long)]
    listen: SocketAddr,
    /// Address every connection is forwarded to.
    #[arg(long)]
    upstream: SocketAddr,
    /// Seed of the jitter and loss draws.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

pub fn relay(args: &RelayArgs) -> anyhow::Result<()> {
    let relay = Relay::start(args.listen, args.upstream, args.seed)
        .with_context(|| format!("starting the relay on {}", args.listen))?;
    println!("relay: listening on {}", relay.listen);
    for line in std::io::stdin().lock().lines() {
        let line = line.context("reading a control line")?;
        let answer = match line.trim() {
            "" => continue,
            "close" => {
                relay.close_all();
                ControlReply {
                    ok: true,
                    closed: Some(true),
                    ..ControlReply::default()
                }
            }
            "stats" => ControlReply {
                ok: true,
                stats: Some(relay.stats()),
                ..ControlReply::default()
            },
            control => match parse_control(control, relay.impairment()) {
                Ok(imp) => {
                    relay.set(imp);
                    ControlReply {
                        ok: true,
                        impairment: Some(imp),
                        ..ControlReply::default()
                    }
                }
                Err(e) => ControlReply {
                    ok: false,
                    error: Some(e),
                    ..ControlReply::default()
                },
            },
        };
        // Through a value: keys sorted at every level, as the `json!` answers were.
        let answer = serde_json::to_value(&answer).map_err(|e| anyhow!("{e}"))?;
        println!("{answer}");
    }
    let stats = serde_json::to_string(&relay.stats()).map_err(|e| anyhow!("{e}"))?;
    println!("{stats}");
    Ok(())
}
