//! Every Zenoh key expression of the system, built in one place from a prefix (default
//! [`DEFAULT_PREFIX`] = `rehabexos`).
//!
//! ```text
//! <prefix>/<joint>/sensor          SensorSample   plant -> agent           (postcard)
//! <prefix>/<joint>/interaction     InteractionSample handle sensor -> agent (postcard)
//! <prefix>/<joint>/command         MotorCommand   agent -> plant           (postcard)
//! <prefix>/<joint>/setpoint        Setpoint       supervisor -> agent      (postcard)
//! <prefix>/<joint>/state           JointState     agent -> supervisor      (postcard)
//! <prefix>/<joint>/status          agent status, human-readable JSON, ~10 Hz
//! <prefix>/<joint>/info            agent queryable: parameters, gains, status (JSON)
//! <prefix>/<joint>/tune            agent queryable: TuneRequest payload, JSON reply
//! <prefix>/<joint>/blackbox        agent queryable: writes a black-box dump, JSON reply
//! <prefix>/plant/truth/<joint>     JointTruth     plant ground truth       (postcard)
//! <prefix>/plant/status            plant status (JSON)
//! <prefix>/plant/info              plant queryable (JSON)
//! <prefix>/supervisor/command      SupervisorCommand                       (postcard)
//! <prefix>/supervisor/status       supervisor status (JSON)
//! <prefix>/supervisor/info         supervisor queryable (JSON)
//! <prefix>/supervisor/tick         SupervisorTick supervisor -> plant, lockstep (postcard)
//! <prefix>/supervisor/operator     supervisor queryable: OperatorRequest payload, JSON reply
//! <prefix>/alive/<process>         liveliness tokens: J1.., plant, supervisor, tools
//! ```
//!
//! `<joint>` is a [`JointId`] name (`J1`); the other second-level chunks (`plant`,
//! `supervisor`, `alive`) can never be joint names, so `<prefix>/*/sensor` is exactly
//! the sensor keys of all joints. The exception is `command`: `<prefix>/*/command` also
//! matches `<prefix>/supervisor/command`, so a subscriber to every joint's motor command
//! must skip that key.
//!
//! No chunk starts with `@`. Zenoh treats such a chunk as verbatim: no wildcard matches
//! it, so a liveliness token `rehabexos/@alive/J1` would be invisible to
//! `rehabexos/**`. The tokens live under a plain `alive` chunk so that a tool asking
//! for `rehabexos/**` (e.g. `z_liveliness -k 'rehabexos/**'`) finds every process.
//! Liveliness tokens are not publications, so an ordinary subscriber on `rehabexos/**`
//! does not receive them; only liveliness subscribers and queries do.

use std::fmt;

use thiserror::Error;

use crate::joint::JointId;

/// The prefix used when none is configured.
pub const DEFAULT_PREFIX: &str = "rehabexos";

/// Liveliness name of the plant process.
pub const PLANT_PROCESS: &str = "plant";
/// Liveliness name of the supervisor process.
pub const SUPERVISOR_PROCESS: &str = "supervisor";

/// A prefix or key chunk that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("key expression {what} {value:?} is not valid: {reason}")]
pub struct KeyError {
    /// What was being checked (`prefix`, `process name`).
    pub what: &'static str,
    pub value: String,
    pub reason: &'static str,
}

/// Checks one or more `/`-separated chunks that must be concrete (no wildcards, no
/// verbatim `@` chunks, no empty chunks).
fn check_chunks(what: &'static str, value: &str) -> Result<(), KeyError> {
    let err = |reason| {
        Err(KeyError {
            what,
            value: value.to_owned(),
            reason,
        })
    };
    if value.is_empty() {
        return err("must not be empty");
    }
    if value.starts_with('/') || value.ends_with('/') {
        return err("must not start or end with '/'");
    }
    if value.split('/').any(str::is_empty) {
        return err("must not contain an empty chunk ('//')");
    }
    if value.contains(['*', '$', '?', '#']) {
        return err("must not contain wildcards or the reserved characters * $ ? #");
    }
    if value.split('/').any(|chunk| chunk.starts_with('@')) {
        return err("no chunk may start with '@' (verbatim chunks are invisible to '**')");
    }
    if value.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return err("must not contain whitespace or control characters");
    }
    Ok(())
}

/// The key expressions of one system, under one prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Default for Keys {
    fn default() -> Self {
        Self {
            prefix: DEFAULT_PREFIX.to_owned(),
        }
    }
}

impl fmt::Display for Keys {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.prefix)
    }
}

impl Keys {
    /// Keys under `prefix`, which may have several chunks (`lab2/rehabexos`) but no
    /// wildcards, no `@` chunks and no empty chunks.
    pub fn new(prefix: &str) -> Result<Self, KeyError> {
        check_chunks("prefix", prefix)?;
        Ok(Self {
            prefix: prefix.to_owned(),
        })
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn joint_key(&self, joint: JointId, leaf: &str) -> String {
        format!("{}/{joint}/{leaf}", self.prefix)
    }

    /// `<prefix>/<joint>/sensor`
    pub fn sensor(&self, joint: JointId) -> String {
        self.joint_key(joint, "sensor")
    }

    /// `<prefix>/<joint>/interaction`: the handle force sensor's interaction torque,
    /// where the joint has one.
    pub fn interaction(&self, joint: JointId) -> String {
        self.joint_key(joint, "interaction")
    }

    /// `<prefix>/<joint>/command`
    pub fn command(&self, joint: JointId) -> String {
        self.joint_key(joint, "command")
    }

    /// `<prefix>/<joint>/setpoint`
    pub fn setpoint(&self, joint: JointId) -> String {
        self.joint_key(joint, "setpoint")
    }

    /// `<prefix>/<joint>/state`
    pub fn state(&self, joint: JointId) -> String {
        self.joint_key(joint, "state")
    }

    /// `<prefix>/<joint>/status` (JSON)
    pub fn status(&self, joint: JointId) -> String {
        self.joint_key(joint, "status")
    }

    /// `<prefix>/<joint>/info` (queryable, JSON)
    pub fn info(&self, joint: JointId) -> String {
        self.joint_key(joint, "info")
    }

    /// `<prefix>/<joint>/blackbox` (queryable, no payload, JSON out): asks the agent
    /// to write its black-box ring to a file (`docs/blackbox.md`).
    pub fn blackbox(&self, joint: JointId) -> String {
        self.joint_key(joint, "blackbox")
    }

    /// `<prefix>/<joint>/tune` (queryable: [`crate::TuneRequest`] in, JSON out): live
    /// tuning of that joint's regulator. The reply says whether the new design was
    /// accepted (and is in force) or why it was refused, with the gains in force.
    pub fn tune(&self, joint: JointId) -> String {
        self.joint_key(joint, "tune")
    }

    /// `<prefix>/plant/truth/<joint>`
    pub fn plant_truth(&self, joint: JointId) -> String {
        format!("{}/plant/truth/{joint}", self.prefix)
    }

    /// `<prefix>/plant/truth/*`: the truth of every joint.
    pub fn plant_truth_all(&self) -> String {
        format!("{}/plant/truth/*", self.prefix)
    }

    /// `<prefix>/plant/status` (JSON)
    pub fn plant_status(&self) -> String {
        format!("{}/plant/status", self.prefix)
    }

    /// `<prefix>/plant/info` (queryable, JSON)
    pub fn plant_info(&self) -> String {
        format!("{}/plant/info", self.prefix)
    }

    /// `<prefix>/supervisor/command`
    pub fn supervisor_command(&self) -> String {
        format!("{}/supervisor/command", self.prefix)
    }

    /// `<prefix>/supervisor/status` (JSON)
    pub fn supervisor_status(&self) -> String {
        format!("{}/supervisor/status", self.prefix)
    }

    /// `<prefix>/supervisor/tick` (lockstep: the supervisor's setpoints are out)
    pub fn supervisor_tick(&self) -> String {
        format!("{}/supervisor/tick", self.prefix)
    }

    /// `<prefix>/supervisor/operator` (queryable: [`crate::OperatorRequest`] in, JSON out)
    pub fn supervisor_operator(&self) -> String {
        format!("{}/supervisor/operator", self.prefix)
    }

    /// `<prefix>/supervisor/info` (queryable, JSON)
    pub fn supervisor_info(&self) -> String {
        format!("{}/supervisor/info", self.prefix)
    }

    /// `<prefix>/*/<leaf>` for a per-joint leaf (`sensor`, `state`, ...): that leaf of
    /// every joint. For `status` and `info` it also matches the plant's and the
    /// supervisor's, which is what a tool asking for every status wants.
    pub fn every_joint(&self, leaf: JointLeaf) -> String {
        format!("{}/*/{}", self.prefix, leaf.as_str())
    }

    /// `<prefix>/alive/<process>`: the liveliness token of a process.
    pub fn alive(&self, process: &str) -> Result<String, KeyError> {
        check_chunks("process name", process)?;
        if process.contains('/') {
            return Err(KeyError {
                what: "process name",
                value: process.to_owned(),
                reason: "must be a single chunk (no '/')",
            });
        }
        Ok(format!("{}/alive/{process}", self.prefix))
    }

    /// `<prefix>/alive/<joint>`: the liveliness token of a joint's agent.
    pub fn alive_agent(&self, joint: JointId) -> String {
        format!("{}/alive/{joint}", self.prefix)
    }

    /// `<prefix>/alive/plant`
    pub fn alive_plant(&self) -> String {
        format!("{}/alive/{PLANT_PROCESS}", self.prefix)
    }

    /// `<prefix>/alive/supervisor`
    pub fn alive_supervisor(&self) -> String {
        format!("{}/alive/{SUPERVISOR_PROCESS}", self.prefix)
    }

    /// `<prefix>/alive/*`: every liveliness token (subscribe or `get` with this).
    pub fn alive_all(&self) -> String {
        format!("{}/alive/*", self.prefix)
    }

    /// The process name of a liveliness key (`<prefix>/alive/J1` gives `J1`).
    pub fn parse_alive<'k>(&self, key: &'k str) -> Option<&'k str> {
        let process = key
            .strip_prefix(self.prefix.as_str())?
            .strip_prefix("/alive/")?;
        (!process.is_empty() && !process.contains('/')).then_some(process)
    }

    /// The joint of a per-joint key (`<prefix>/J1/state`) or a truth key
    /// (`<prefix>/plant/truth/J1`) or an agent's liveliness key.
    pub fn joint_of(&self, key: &str) -> Option<JointId> {
        let rest = key.strip_prefix(self.prefix.as_str())?.strip_prefix('/')?;
        let mut chunks = rest.split('/');
        match (chunks.next(), chunks.next(), chunks.next(), chunks.next()) {
            (Some("plant"), Some("truth"), Some(joint), None)
            | (Some("alive"), Some(joint), None, None)
            | (Some(joint), Some(_), None, None) => joint.parse().ok(),
            _ => None,
        }
    }

    /// `<prefix>/**`: everything of this system.
    pub fn everything(&self) -> String {
        format!("{}/**", self.prefix)
    }

    /// All keys of one joint, built once (for a process that declares them at start-up).
    pub fn joint(&self, joint: JointId) -> JointKeys {
        JointKeys {
            joint,
            sensor: self.sensor(joint),
            interaction: self.interaction(joint),
            command: self.command(joint),
            setpoint: self.setpoint(joint),
            state: self.state(joint),
            status: self.status(joint),
            info: self.info(joint),
            tune: self.tune(joint),
            blackbox: self.blackbox(joint),
            truth: self.plant_truth(joint),
            alive: self.alive_agent(joint),
        }
    }
}

/// The per-joint leaves, for [`Keys::every_joint`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointLeaf {
    Sensor,
    Interaction,
    Command,
    Setpoint,
    State,
    Status,
    Info,
    Tune,
    Blackbox,
}

impl JointLeaf {
    pub const fn as_str(self) -> &'static str {
        match self {
            JointLeaf::Sensor => "sensor",
            JointLeaf::Interaction => "interaction",
            JointLeaf::Command => "command",
            JointLeaf::Setpoint => "setpoint",
            JointLeaf::State => "state",
            JointLeaf::Status => "status",
            JointLeaf::Info => "info",
            JointLeaf::Tune => "tune",
            JointLeaf::Blackbox => "blackbox",
        }
    }
}

/// Every key of one joint; see [`Keys`] for the layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JointKeys {
    pub joint: JointId,
    pub sensor: String,
    pub interaction: String,
    pub command: String,
    pub setpoint: String,
    pub state: String,
    pub status: String,
    pub info: String,
    pub tune: String,
    pub blackbox: String,
    pub truth: String,
    pub alive: String,
}
