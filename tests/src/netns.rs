//! Network namespaces standing for compute nodes, for the multi-process tests that run
//! across them (`tests/tests/netns.rs`, `tests/tests/netns_faults.rs`): one namespace per
//! node, each with only its loopback and one veth end (`eth0`, in 10.213.0.0/24), the
//! other ends on a Linux bridge in a separate "switch" namespace. Needs root and iproute2;
//! [`net_or_panic`] fails with the reason. The tests are ignored instead only where the
//! build probe (`tests/build.rs`) could not make namespaces and `REHABEXOS_SKIP_NETNS=1`.

use std::process::Command;

use crate::system::Node;

/// Runs `ip ARGS`; the error names the command, its exit status and its stderr.
pub fn ip(args: &[&str]) -> Result<String, String> {
    let line = format!("ip {}", args.join(" "));
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `{line}`: {e}"))?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(format!(
            "`{line}` failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// One compute node: its name, namespace and address.
pub struct NetNode {
    pub name: &'static str,
    pub netns: String,
    pub addr: String,
}

/// The namespaces of one run; dropping it (also when the test panics) deletes them, and
/// with them the veth pairs and the bridge.
pub struct Net {
    pub switch: String,
    pub nodes: Vec<NetNode>,
    /// Every namespace made so far, deleted on drop even if making the rest failed.
    created: Vec<String>,
}

impl Net {
    /// Makes the switch namespace with its bridge and one namespace per `(name, host)`
    /// node at `10.213.0.<host>/24`, linked to the bridge. Names carry the pid and the
    /// clock, so concurrent or left-over runs never collide.
    pub fn create(nodes: &[(&'static str, u8)]) -> Result<Net, String> {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let tag = format!("rexo-{}-{:05x}", std::process::id(), nanos & 0xfffff);
        let mut net = Net {
            switch: format!("{tag}-switch"),
            nodes: Vec::new(),
            created: Vec::new(),
        };
        ip(&["netns", "add", &net.switch])?;
        net.created.push(net.switch.clone());
        let sw = net.switch.clone();
        ip(&["-n", &sw, "link", "set", "lo", "up"])?;
        ip(&["-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &sw, "link", "set", "br0", "up"])?;
        for &(name, host) in nodes {
            let netns = format!("{tag}-{name}");
            let addr = format!("10.213.0.{host}");
            ip(&["netns", "add", &netns])?;
            net.created.push(netns.clone());
            // Both ends are made in their namespaces: no name in the test's namespace.
            let port = format!("v-{name}");
            ip(&[
                "-n", &sw, "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns",
                &netns,
            ])?;
            ip(&["-n", &sw, "link", "set", &port, "master", "br0"])?;
            ip(&["-n", &sw, "link", "set", &port, "up"])?;
            ip(&[
                "-n",
                &netns,
                "addr",
                "add",
                &format!("{addr}/24"),
                "dev",
                "eth0",
            ])?;
            ip(&["-n", &netns, "link", "set", "eth0", "up"])?;
            ip(&["-n", &netns, "link", "set", "lo", "up"])?;
            net.nodes.push(NetNode { name, netns, addr });
        }
        Ok(net)
    }

    pub fn node(&self, name: &str) -> &NetNode {
        self.nodes
            .iter()
            .find(|n| n.name == name)
            .unwrap_or_else(|| panic!("no node {name}"))
    }

    /// A process on node `name`, listening on its address (any free port).
    pub fn member(&self, name: &str) -> Node {
        let n = self.node(name);
        Node::in_netns(&n.netns, &format!("tcp/{}:0", n.addr))
    }
}

impl Net {
    /// Takes `name`'s link to the switch down (a partition) or up again.
    pub fn set_link(&self, name: &str, up: bool) -> Result<(), String> {
        let node = self
            .nodes
            .iter()
            .find(|n| n.name == name)
            .ok_or(format!("no node {name}"))?;
        ip(&[
            "-n",
            &node.netns,
            "link",
            "set",
            "eth0",
            if up { "up" } else { "down" },
        ])
        .map(|_| ())
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for netns in self.created.iter().rev() {
            if let Err(e) = ip(&["netns", "del", netns]) {
                eprintln!("netns cleanup: {e}");
            }
        }
    }
}

/// The namespaces, or a panic saying why they cannot be made here. A test that gets here
/// was not ignored, so it must fail rather than return and be counted as passed.
pub fn net_or_panic(nodes: &[(&'static str, u8)]) -> Net {
    let why = match Net::create(nodes) {
        Ok(net) => return net,
        Err(why) => why,
    };
    // /proc/self belongs to the process's effective user.
    let uid = std::fs::metadata("/proc/self").map_or_else(
        |_| String::from("unknown"),
        |m| std::os::unix::fs::MetadataExt::uid(&m).to_string(),
    );
    let message = format!(
        "the network-namespace test cannot run here: {why}. It makes network namespaces, \
         veth pairs and a bridge with iproute2's `ip`, which needs root (running as uid \
         {uid}) and a kernel with network namespaces, veth and bridge support"
    );
    let hint = if cfg!(rehabexos_netns) {
        "The build probe (tests/build.rs) could make them; `touch tests/build.rs` to probe again"
    } else if cfg!(rehabexos_skip_netns) {
        "It is ignored (REHABEXOS_SKIP_NETNS=1) unless ignored tests are asked for"
    } else {
        "Build and run with REHABEXOS_SKIP_NETNS=1 to have it ignored (reported as skipped)"
    };
    panic!("{message}. {hint}.");
}
