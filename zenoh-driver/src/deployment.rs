//! The deployment file: the compute nodes, which process runs on which, how the
//! processes reach each other and each one's identity and flags, in one TOML file for
//! the whole system (docs/deployment.md). Every binary takes `--deployment FILE --node
//! NAME` and gets its flags from it ([`expand_args`]; flags given on the command line
//! still win); `exo-lab deploy` checks the file, prints the command lines, writes the
//! systemd units and makes the certificates.
//!
//! Every link of a deployment is TLS with mutual authentication and the ACL: each
//! process is given its role's zenoh file from `security_dir` (`-c`), the CA and its own
//! certificate from `certs_dir` (`--tls-ca`, `--tls-cert`, `--tls-key`), a `tls/`
//! listen endpoint on its node's address and fixed port, and the plant's endpoint to
//! connect to. Validation is structural here ([`Deployment::problems`]); the files a
//! deployment names are checked by `exo-lab deploy check`.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsString;
use std::net::IpAddr;
use std::path::{Path, PathBuf};

use protocol::{JointId, Keys, Pacing};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::realtime::CpuList;

/// Why a deployment file cannot be used.
#[derive(Debug, Error)]
pub enum DeploymentError {
    #[error("deployment file {file}: {message}")]
    Read { file: PathBuf, message: String },
    #[error("deployment file {file}: {message}")]
    Invalid { file: PathBuf, message: String },
    #[error("deployment file {file}: {problems}")]
    Problems { file: PathBuf, problems: String },
    #[error("deployment file {file}: {message}")]
    NoProcess { file: PathBuf, message: String },
    #[error("{0}")]
    Args(String),
}

/// What a process of the deployment is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProcessKind {
    /// `sim-plant run`, or the drives' process behind the joints' I/O: the hub.
    Plant,
    /// `supervisor run`.
    Supervisor,
    /// `joint-agent run --joint J`.
    Agent,
    /// An operator station: the supervisor's and the agents' tools (`supervisor estop`,
    /// `joint-agent tune`), with the supervisor's identity (the ACL's `operate` rule).
    Operator,
    /// A read-only station (status, info, liveliness), with the `monitor` identity.
    Monitor,
}

impl ProcessKind {
    pub const fn as_str(self) -> &'static str {
        match self {
            ProcessKind::Plant => "plant",
            ProcessKind::Supervisor => "supervisor",
            ProcessKind::Agent => "agent",
            ProcessKind::Operator => "operator",
            ProcessKind::Monitor => "monitor",
        }
    }

    /// Whether it is a long-running control process (a listen port, real-time flags).
    pub const fn is_control(self) -> bool {
        matches!(
            self,
            ProcessKind::Plant | ProcessKind::Supervisor | ProcessKind::Agent
        )
    }

    /// Its role file in `security_dir`.
    pub const fn role_file(self) -> &'static str {
        match self {
            ProcessKind::Plant => "plant.json5",
            ProcessKind::Supervisor | ProcessKind::Operator => "supervisor.json5",
            ProcessKind::Agent => "agent.json5",
            ProcessKind::Monitor => "monitor.json5",
        }
    }
}

/// One compute node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    pub name: String,
    /// The address the node's processes listen on and the others reach it at.
    pub address: IpAddr,
    /// `--rt-priority` of the node's control processes (a process's own wins).
    pub rt_priority: Option<u8>,
    /// CPUs the node's control processes run on, e.g. `"2-3"` (a process's own wins).
    pub cpus: Option<String>,
}

/// One process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    pub run: ProcessKind,
    /// The node it runs on.
    pub node: String,
    /// The joint of an agent.
    pub joint: Option<String>,
    /// The fixed port it listens on (control processes only; a firewall opens it).
    pub port: Option<u16>,
    pub rt_priority: Option<u8>,
    pub cpus: Option<String>,
    /// The certificate's common name; default: `plant`, `supervisor`, `agent-J<n>`, the
    /// supervisor's for an operator station, `monitor`.
    pub identity: Option<String>,
    /// Further flags of the process, e.g. `["--friction-model"]` for an agent.
    #[serde(default)]
    pub args: Vec<String>,
}

impl ProcessSpec {
    /// The identity (certificate CN) it runs with.
    pub fn identity(&self) -> String {
        if let Some(identity) = &self.identity {
            return identity.clone();
        }
        match self.run {
            ProcessKind::Plant => String::from("plant"),
            ProcessKind::Supervisor | ProcessKind::Operator => String::from("supervisor"),
            ProcessKind::Agent => format!("agent-{}", self.joint.as_deref().unwrap_or("?")),
            ProcessKind::Monitor => String::from("monitor"),
        }
    }

    /// A name for messages: `agent J1 on node-j1`.
    pub fn label(&self) -> String {
        match &self.joint {
            Some(joint) => format!("{} {joint} on {}", self.run.as_str(), self.node),
            None => format!("{} on {}", self.run.as_str(), self.node),
        }
    }
}

/// The file as written (module documentation; docs/deployment.md has an example).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeploymentFile {
    /// Key prefix of every process (the ACL of the role files names its keys).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// `realtime` (default) or `lockstep`.
    #[serde(default = "default_timing")]
    pub timing: Pacing,
    /// The plant's scenario.
    #[serde(default = "default_scenario")]
    pub scenario: String,
    /// The zenoh role files (`plant.json5`, ...), relative to this file.
    pub security_dir: PathBuf,
    /// The CA and every identity's certificate and key, relative to this file.
    pub certs_dir: PathBuf,
    /// Validity of the certificates `exo-lab deploy certs` makes, days.
    #[serde(default = "default_cert_days")]
    pub cert_days: u32,
    #[serde(default)]
    pub nodes: Vec<NodeSpec>,
    #[serde(default)]
    pub processes: Vec<ProcessSpec>,
}

fn default_prefix() -> String {
    protocol::keys::DEFAULT_PREFIX.to_owned()
}

fn default_timing() -> Pacing {
    Pacing::RealTime
}

fn default_scenario() -> String {
    String::from("arm-hold")
}

fn default_cert_days() -> u32 {
    825
}

/// A deployment file read, with the directory its relative paths start from.
#[derive(Debug, Clone, PartialEq)]
pub struct Deployment {
    pub path: PathBuf,
    pub file: DeploymentFile,
    base: PathBuf,
}

/// The program a binary is, for [`expand_args`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Program {
    SimPlant,
    Supervisor,
    JointAgent,
}

impl Deployment {
    /// Reads and parses `path` (unknown fields are refused by name).
    pub fn load(path: &Path) -> Result<Deployment, DeploymentError> {
        let text = std::fs::read_to_string(path).map_err(|e| DeploymentError::Read {
            file: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Deployment::parse(path, &text)
    }

    /// Parses `text` as the file at `path`.
    pub fn parse(path: &Path, text: &str) -> Result<Deployment, DeploymentError> {
        let file: DeploymentFile = toml::from_str(text).map_err(|e| DeploymentError::Invalid {
            file: path.to_path_buf(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Ok(Deployment {
            path: path.to_path_buf(),
            file,
            base,
        })
    }

    /// A path of the file, relative ones from the file's directory.
    pub fn resolve(&self, path: &Path) -> PathBuf {
        if path.is_absolute() {
            path.to_path_buf()
        } else {
            self.base.join(path)
        }
    }

    pub fn security_dir(&self) -> PathBuf {
        self.resolve(&self.file.security_dir)
    }

    pub fn certs_dir(&self) -> PathBuf {
        self.resolve(&self.file.certs_dir)
    }

    pub fn node(&self, name: &str) -> Option<&NodeSpec> {
        self.file.nodes.iter().find(|n| n.name == name)
    }

    /// The plant, the hub every other process connects to.
    pub fn plant(&self) -> Option<&ProcessSpec> {
        self.file
            .processes
            .iter()
            .find(|p| p.run == ProcessKind::Plant)
    }

    /// Every identity a process of the deployment runs with.
    pub fn identities(&self) -> BTreeSet<String> {
        self.file
            .processes
            .iter()
            .map(ProcessSpec::identity)
            .collect()
    }

    /// The plant's `tls/` endpoint.
    pub fn hub_endpoint(&self) -> Option<String> {
        let plant = self.plant()?;
        let node = self.node(&plant.node)?;
        Some(tls_endpoint(node.address, plant.port?))
    }

    /// Everything structurally wrong with the deployment, each named; empty when it
    /// fits together. The files it names are not read here.
    pub fn problems(&self) -> Vec<String> {
        let mut problems = Vec::new();
        let file = &self.file;
        if let Err(e) = Keys::new(&file.prefix) {
            problems.push(format!("prefix {:?}: {e}", file.prefix));
        }
        if file.nodes.is_empty() {
            problems.push(String::from("no [[nodes]]"));
        }
        let mut names = BTreeSet::new();
        let mut addresses = BTreeMap::new();
        for node in &file.nodes {
            if node.name.trim().is_empty() {
                problems.push(String::from("a node without a name"));
            }
            if !names.insert(node.name.as_str()) {
                problems.push(format!("node {:?} is listed twice", node.name));
            }
            if let Some(other) = addresses.insert(node.address, node.name.as_str()) {
                problems.push(format!(
                    "nodes {other:?} and {:?} have the same address {}",
                    node.name, node.address
                ));
            }
            if node.address.is_unspecified() || node.address.is_multicast() {
                problems.push(format!(
                    "node {:?}: address {} is not one the others can connect to",
                    node.name, node.address
                ));
            }
            check_realtime(
                &format!("node {:?}", node.name),
                node.rt_priority,
                node.cpus.as_deref(),
                &mut problems,
            );
        }
        if file.nodes.len() > 1
            && let Some(node) = file.nodes.iter().find(|n| n.address.is_loopback())
        {
            problems.push(format!(
                "node {:?} is on loopback ({}), which the other nodes cannot reach: the mesh \
                 would not be complete",
                node.name, node.address
            ));
        }
        let count = |kind| file.processes.iter().filter(|p| p.run == kind).count();
        for (kind, what) in [
            (ProcessKind::Plant, "plant (the hub)"),
            (ProcessKind::Supervisor, "supervisor"),
        ] {
            match count(kind) {
                1 => {}
                0 => problems.push(format!("no {what} process (run = \"{}\")", kind.as_str())),
                n => problems.push(format!("{n} {what} processes: there must be one")),
            }
        }
        let mut joints = BTreeSet::new();
        let mut endpoints = BTreeMap::new();
        for process in &file.processes {
            let label = process.label();
            if self.node(&process.node).is_none() {
                problems.push(format!("{label}: no node {:?} in [[nodes]]", process.node));
            }
            match (process.run, &process.joint) {
                (ProcessKind::Agent, None) => {
                    problems.push(format!(
                        "{label}: an agent needs its joint (joint = \"J1\")"
                    ));
                }
                (ProcessKind::Agent, Some(joint)) => match joint.parse::<JointId>() {
                    Ok(id) => {
                        if !joints.insert(id) {
                            problems.push(format!("joint {joint} has two agents"));
                        }
                    }
                    Err(e) => problems.push(format!("{label}: joint {joint:?}: {e}")),
                },
                (_, Some(joint)) => {
                    problems.push(format!("{label}: joint = {joint:?} is only for an agent"))
                }
                (_, None) => {}
            }
            match (process.run.is_control(), process.port) {
                (true, None) => problems.push(format!(
                    "{label}: no port (a control process listens on a fixed one)"
                )),
                (true, Some(0)) => problems.push(format!(
                    "{label}: port 0 (any free port) cannot be opened in a firewall or \
                     reached by the others; give a fixed one"
                )),
                (true, Some(port)) => {
                    if let Some(other) =
                        endpoints.insert((process.node.clone(), port), label.clone())
                    {
                        problems.push(format!("{label} and {other} both listen on port {port}"));
                    }
                }
                (false, Some(port)) => problems.push(format!(
                    "{label}: port {port}: an operator or monitor station does not listen \
                     (it connects to the plant as a zenoh client)"
                )),
                (false, None) => {}
            }
            if !process.run.is_control()
                && (process.rt_priority.is_some() || process.cpus.is_some())
            {
                problems.push(format!(
                    "{label}: rt_priority and cpus are for control processes"
                ));
            }
            check_realtime(
                &label,
                process.rt_priority,
                process.cpus.as_deref(),
                &mut problems,
            );
            let identity = process.identity();
            if identity.is_empty() || identity.contains(['/', '\\', ' ']) {
                problems.push(format!(
                    "{label}: identity {identity:?} cannot name a certificate file"
                ));
            }
        }
        problems
    }

    /// Fails with every problem of [`Self::problems`], if any.
    pub fn validate(&self) -> Result<(), DeploymentError> {
        let problems = self.problems();
        if problems.is_empty() {
            Ok(())
        } else {
            Err(DeploymentError::Problems {
                file: self.path.clone(),
                problems: problems.join("; "),
            })
        }
    }

    /// The process `kind` on `node` (with `joint` for an agent when the node has several).
    pub fn process(
        &self,
        node: &str,
        kind: ProcessKind,
        joint: Option<&str>,
    ) -> Result<&ProcessSpec, DeploymentError> {
        let on_node: Vec<&ProcessSpec> = self
            .file
            .processes
            .iter()
            .filter(|p| p.node == node && p.run == kind)
            .filter(|p| joint.is_none_or(|j| p.joint.as_deref() == Some(j)))
            .collect();
        let no_process = |message: String| DeploymentError::NoProcess {
            file: self.path.clone(),
            message,
        };
        match on_node.as_slice() {
            [one] => Ok(one),
            [] => Err(no_process(format!(
                "no {}{} on node {node:?}",
                kind.as_str(),
                joint.map(|j| format!(" {j}")).unwrap_or_default()
            ))),
            several => Err(no_process(format!(
                "node {node:?} runs {} {}s: say which with --joint",
                several.len(),
                kind.as_str()
            ))),
        }
    }

    /// The flags `process` gets from the deployment, in the order `deploy show` prints
    /// them: the session (prefix, role file, CA, identity, endpoints), then for a control
    /// process its pacing, scenario or joint and real-time flags; then its own `args`.
    pub fn flags(&self, process: &ProcessSpec) -> ProcessFlags {
        let mut flags = Vec::new();
        let push = |flags: &mut Vec<(&'static str, String)>, flag: &'static str, value: String| {
            flags.push((flag, value));
        };
        let certs = self.certs_dir();
        let identity = process.identity();
        push(&mut flags, "--prefix", self.file.prefix.clone());
        push(
            &mut flags,
            "-c",
            path_text(&self.security_dir().join(process.run.role_file())),
        );
        push(&mut flags, "--tls-ca", path_text(&certs.join("ca.pem")));
        push(
            &mut flags,
            "--tls-cert",
            path_text(&certs.join(format!("{identity}.pem"))),
        );
        push(
            &mut flags,
            "--tls-key",
            path_text(&certs.join(format!("{identity}.key"))),
        );
        let node = self.node(&process.node);
        if let (Some(node), Some(port), true) = (node, process.port, process.run.is_control()) {
            push(&mut flags, "-l", tls_endpoint(node.address, port));
        }
        if process.run != ProcessKind::Plant
            && let Some(hub) = self.hub_endpoint()
        {
            push(&mut flags, "-e", hub);
        }
        if let (Some(node), false) = (node, process.run.is_control()) {
            // A station's tools are peers on their node's address, any free port: through
            // TLS and the access control a client of the hub got no answer (zenoh 1.10.2).
            push(&mut flags, "-l", tls_endpoint(node.address, 0));
        }
        if process.run.is_control() {
            push(&mut flags, "--timing", self.file.timing.as_str().to_owned());
            match process.run {
                ProcessKind::Plant => push(&mut flags, "--scenario", self.file.scenario.clone()),
                ProcessKind::Agent => {
                    if let Some(joint) = &process.joint {
                        push(&mut flags, "--joint", joint.clone());
                    }
                }
                _ => {}
            }
            let rt = process.rt_priority.or(node.and_then(|n| n.rt_priority));
            if let Some(priority) = rt {
                push(&mut flags, "--rt-priority", priority.to_string());
            }
            let cpus = process.cpus.clone().or(node.and_then(|n| n.cpus.clone()));
            if let Some(cpus) = cpus {
                push(&mut flags, "--cpus", cpus);
            }
        }
        ProcessFlags {
            pairs: flags,
            extra: process.args.clone(),
        }
    }

    /// The program and subcommand of `process`: `sim-plant run`, ..., `supervisor status`
    /// for an operator or monitor station.
    pub fn program(process: &ProcessSpec) -> [&'static str; 2] {
        match process.run {
            ProcessKind::Plant => ["sim-plant", "run"],
            ProcessKind::Supervisor => ["supervisor", "run"],
            ProcessKind::Agent => ["joint-agent", "run"],
            ProcessKind::Operator | ProcessKind::Monitor => ["supervisor", "status"],
        }
    }

    /// The exact command line of `process`, one shell-quoted string.
    pub fn command_line(&self, process: &ProcessSpec) -> String {
        let mut words: Vec<String> = Deployment::program(process)
            .iter()
            .map(|w| (*w).to_owned())
            .collect();
        words.extend(self.flags(process).words());
        words
            .iter()
            .map(|w| shell_quote(w))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// A process's flags from its deployment: flag and value pairs, then its own `args`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcessFlags {
    pub pairs: Vec<(&'static str, String)>,
    pub extra: Vec<String>,
}

impl ProcessFlags {
    /// Every word, in order.
    pub fn words(&self) -> Vec<String> {
        let mut words = Vec::new();
        for (flag, value) in &self.pairs {
            words.push((*flag).to_owned());
            words.push(value.clone());
        }
        words.extend(self.extra.iter().cloned());
        words
    }
}

fn check_realtime(label: &str, rt: Option<u8>, cpus: Option<&str>, problems: &mut Vec<String>) {
    if let Some(priority) = rt
        && !(1..=99).contains(&priority)
    {
        problems.push(format!("{label}: rt_priority {priority} is not in 1-99"));
    }
    if let Some(cpus) = cpus
        && let Err(e) = cpus.parse::<CpuList>()
    {
        problems.push(format!("{label}: cpus {cpus:?}: {e}"));
    }
}

/// `tls/ADDRESS:PORT`, with an IPv6 address in brackets.
pub fn tls_endpoint(address: IpAddr, port: u16) -> String {
    match address {
        IpAddr::V4(v4) => format!("tls/{v4}:{port}"),
        IpAddr::V6(v6) => format!("tls/[{v6}]:{port}"),
    }
}

fn path_text(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

/// A word as a POSIX shell reads it back: bare when it is safe, else in single quotes.
pub fn shell_quote(word: &str) -> String {
    let safe = !word.is_empty()
        && word
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./:=,+@%[]".contains(c));
    if safe {
        word.to_owned()
    } else {
        format!("'{}'", word.replace('\'', r"'\''"))
    }
}

/// Flags a user may give that a deployment also sets, with their other spellings.
const ALIASES: [(&str, &str); 4] = [
    ("-l", "--listen"),
    ("-e", "--connect"),
    ("-c", "--zenoh-config"),
    ("--joint", "--joint"),
];

/// Whether `argv` gives `flag` (or one of its spellings) explicitly.
fn gives(argv: &[String], flag: &str) -> bool {
    let spellings: Vec<&str> = ALIASES
        .iter()
        .find(|(short, long)| *short == flag || *long == flag)
        .map_or(vec![flag], |(short, long)| vec![*short, *long]);
    argv.iter().any(|word| {
        spellings.iter().any(|s| {
            word == s
                || word
                    .strip_prefix(s)
                    .is_some_and(|rest| rest.starts_with('='))
        })
    })
}

/// The value of `--flag VALUE` or `--flag=VALUE` in `argv`.
fn value_of(argv: &[String], flag: &str) -> Option<String> {
    argv.iter().enumerate().find_map(|(i, word)| {
        if word == flag {
            argv.get(i + 1).cloned()
        } else {
            word.strip_prefix(flag)
                .and_then(|rest| rest.strip_prefix('='))
                .map(str::to_owned)
        }
    })
}

/// A binary's command line with the flags its deployment gives it: with `--deployment
/// FILE --node NAME` (after the subcommand), the process of this program on that node
/// is looked up (an agent by `--joint` when the node runs several; a tool subcommand is
/// the node's operator station, else its monitor), and each of its flags that the
/// command line does not give itself is inserted after the subcommand. Without
/// `--deployment`, `argv` is returned as it is. The file is validated first.
pub fn expand_args(
    argv: impl IntoIterator<Item = OsString>,
    program: Program,
) -> Result<Vec<OsString>, DeploymentError> {
    let argv: Vec<OsString> = argv.into_iter().collect();
    let words: Vec<String> = argv
        .iter()
        .map(|w| w.to_string_lossy().into_owned())
        .collect();
    let Some(file) = value_of(&words, "--deployment") else {
        return Ok(argv);
    };
    let node = value_of(&words, "--node").ok_or_else(|| {
        DeploymentError::Args(format!(
            "--deployment {file} needs --node NAME: which node this is"
        ))
    })?;
    let subcommand = words.get(1).map(String::as_str).unwrap_or_default();
    let deployment = Deployment::load(Path::new(&file))?;
    deployment.validate()?;
    let joint = value_of(&words, "--joint");
    let process = match (program, subcommand) {
        (Program::SimPlant, _) => deployment.process(&node, ProcessKind::Plant, None)?,
        (Program::Supervisor, "run") => deployment.process(&node, ProcessKind::Supervisor, None)?,
        (Program::JointAgent, "run") => {
            deployment.process(&node, ProcessKind::Agent, joint.as_deref())?
        }
        (Program::Supervisor | Program::JointAgent, _) => deployment
            .process(&node, ProcessKind::Operator, None)
            .or_else(|_| deployment.process(&node, ProcessKind::Monitor, None))?,
    };
    let flags = deployment.flags(process);
    let mut derived: Vec<OsString> = Vec::new();
    for (flag, value) in &flags.pairs {
        if !gives(&words, flag) {
            derived.extend([OsString::from(flag), OsString::from(value)]);
        }
    }
    // The file's own `args` go in only where the command line does not name the flag.
    let mut extra = flags.extra.iter().peekable();
    while let Some(word) = extra.next() {
        let value = extra.next_if(|next| !next.starts_with("--"));
        if !word.starts_with('-') || !gives(&words, word) {
            derived.push(OsString::from(word));
            derived.extend(value.map(OsString::from));
        }
    }
    let at = argv.len().min(2);
    let mut out = argv[..at].to_vec();
    out.extend(derived);
    out.extend(argv[at..].iter().cloned());
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests;
