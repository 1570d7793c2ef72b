//! Probes what the privileged tests need, once per build, and says so by `cfg`, so a test
//! that cannot run here is ignored with the reason (nextest reports it SKIPPED), never
//! counted as passed:
//!
//! - `rehabexos_netns`: network namespaces with a bridge and veth pairs can be made (root,
//!   iproute2). Without them the network-namespace tests still run and fail with the
//!   reason, so CI cannot lose them silently; building with `REHABEXOS_SKIP_NETNS=1`
//!   (`rehabexos_skip_netns`) ignores them instead.
//! - `rehabexos_sched_fifo`: `chrt -f 7 true` succeeds (root, CAP_SYS_NICE or an
//!   RLIMIT_RTPRIO of at least 7); the `--rt-priority` runs are ignored without it.
//! - `rehabexos_drop_rt_privilege`: a child without that privilege can be started (not
//!   root with CAP_SYS_NICE, or `setpriv` there to drop it); the refusal test needs it.
//!
//! The answers are kept until this file, `REHABEXOS_SKIP_NETNS` or `USER` changes
//! (`touch tests/build.rs` probes again); a test the probe let run fails if what it needs
//! has gone by then.

use std::process::Command;

/// The highest `--rt-priority` the real-time tests ask for.
const FIFO_PRIORITY: &str = "7";

fn main() {
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=REHABEXOS_SKIP_NETNS");
    // A build as another user (under sudo, say) has other privileges: probe again.
    println!("cargo::rerun-if-env-changed=USER");
    for cfg in [
        "rehabexos_netns",
        "rehabexos_skip_netns",
        "rehabexos_sched_fifo",
        "rehabexos_drop_rt_privilege",
    ] {
        println!("cargo::rustc-check-cfg=cfg({cfg})");
    }

    let skip_netns = std::env::var("REHABEXOS_SKIP_NETNS").is_ok_and(|v| v == "1");
    if skip_netns {
        println!("cargo::rustc-cfg=rehabexos_skip_netns");
    }
    match probe_netns() {
        Ok(()) => println!("cargo::rustc-cfg=rehabexos_netns"),
        // Only an explicit skip is worth a warning: otherwise the tests fail saying why.
        Err(why) if skip_netns => println!(
            "cargo::warning=network-namespace tests ignored (REHABEXOS_SKIP_NETNS=1): {} \
             (effective uid {})",
            why.replace('\n', "; "),
            effective_uid().map_or_else(|| "unknown".to_owned(), |u| u.to_string())
        ),
        Err(_) => {}
    }

    if succeeds("chrt", &["-f", FIFO_PRIORITY, "true"]) {
        println!("cargo::rustc-cfg=rehabexos_sched_fifo");
    }
    // Root's children keep CAP_SYS_NICE through `ulimit -r 0`; only setpriv takes it away.
    if !children_of_root_get_sys_nice() || succeeds("setpriv", &["--version"]) {
        println!("cargo::rustc-cfg=rehabexos_drop_rt_privilege");
    }
}

/// Makes, uses and deletes a namespace the way the tests do (`tests/src/netns.rs`).
fn probe_netns() -> Result<(), String> {
    let name = format!("rexo-probe-{}", std::process::id());
    ip(&["netns", "add", &name])?;
    let used = (|| {
        ip(&["-n", &name, "link", "add", "br0", "type", "bridge"])?;
        ip(&[
            "-n", &name, "link", "add", "v0", "type", "veth", "peer", "name", "v1",
        ])?;
        ip(&["netns", "exec", &name, "true"])
    })();
    // Deleted even if using it failed; the veth pair and the bridge go with it.
    let deleted = ip(&["netns", "del", &name]);
    used.and(deleted)
}

fn ip(args: &[&str]) -> Result<(), String> {
    let line = format!("ip {}", args.join(" "));
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `{line}`: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{line}` failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

fn succeeds(program: &str, args: &[&str]) -> bool {
    Command::new(program)
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success())
}

/// The second field of `Uid:` in /proc/self/status (real, effective, saved, filesystem).
fn effective_uid() -> Option<u32> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find_map(|l| l.strip_prefix("Uid:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Whether this process is root with CAP_SYS_NICE in its bounding set, which its children
/// then hold whatever their RLIMIT_RTPRIO (as the refusal test reckons it; unreadable
/// counts as yes).
fn children_of_root_get_sys_nice() -> bool {
    const CAP_SYS_NICE: u32 = 23;
    let Ok(status) = std::fs::read_to_string("/proc/self/status") else {
        return true;
    };
    let field = |name: &str| status.lines().find_map(|l| l.strip_prefix(name));
    let root = field("Uid:").and_then(|v| v.split_whitespace().nth(1)) == Some("0");
    let bounding = field("CapBnd:").and_then(|v| u64::from_str_radix(v.trim(), 16).ok());
    root && bounding.is_none_or(|caps| caps & (1 << CAP_SYS_NICE) != 0)
}
