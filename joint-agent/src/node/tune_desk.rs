//! [`TuneDesk`]: the designer's side of live tuning, pure. It turns a tune query's bytes
//! into a validated [`Candidate`] (or the refusal to answer with) and writes the answer
//! once the node has installed it. Designing takes milliseconds, so the driver runs it
//! off the control step (the process on a thread of its own) and hands the candidate to
//! [`super::AgentNode::install`].

use protocol::JointId;
use protocol::status::agent::{AgentInfo, AgentTuning, TuneReply};
use serde_json::Value;

use crate::agent::AgentCore;
use crate::retune::{Candidate, DesignInputs, TuneChange, TuneRules, design_candidate};

/// What the regulator in force was designed from, and the rules a retune must pass.
#[derive(Debug, Clone)]
pub struct TuneDesk {
    joint: JointId,
    /// As the desk last saw it installed (a retune starts from it).
    in_force: DesignInputs,
    gains_in_force: Value,
    tuning: AgentTuning,
    rules: TuneRules,
    /// The fallback law's `q1`, designed again with each retune.
    fallback_q1: Option<f64>,
    /// The agent schedules its designs over the link inertia: a retune would need the
    /// whole table designed again, which is refused.
    scheduled: bool,
}

impl TuneDesk {
    /// The desk for `core`'s regulator in force.
    pub fn new(core: &AgentCore) -> Self {
        Self {
            joint: core.params().joint,
            in_force: *core.design_inputs(),
            gains_in_force: core.gains_in_force().clone(),
            tuning: core.tuning(),
            rules: core.params().tune_rules(),
            fallback_q1: core.fallback_q1(),
            scheduled: core.schedule().is_some(),
        }
    }

    /// The answer refusing a retune for `reason`, with the gains still in force.
    pub fn refused(&self, reason: String) -> TuneReply {
        TuneReply {
            accepted: false,
            reason: Some(reason),
            joint: self.joint,
            gains_in_force: self.gains_in_force.clone(),
            tuning: self.tuning,
            closed_loop_spectral_radius: None,
            design_us: None,
        }
    }

    /// Designs and validates the regulator a tune query asks for (`payload`: its
    /// `TuneRequest`), or the reason to refuse it ([`Self::refused`]). Heavy: never on the
    /// control step.
    pub fn design(&self, payload: Option<&[u8]>) -> Result<Candidate, String> {
        let request = match payload.map(protocol::decode::<protocol::TuneRequest>) {
            None => return Err("the query carries no TuneRequest payload".into()),
            Some(Err(e)) => return Err(format!("malformed request: {e}")),
            Some(Ok(request)) => request,
        };
        if request.joint != self.joint {
            return Err(format!(
                "request for joint {}, this agent is {}",
                request.joint, self.joint
            ));
        }
        if self.scheduled {
            return Err(
                "this agent schedules its gains over the link inertia (--gain-schedule): its table of designs is checked at start-up, not retuned live; restart it with the new tuning in its configuration"
                    .into(),
            );
        }
        design_candidate(
            &self.in_force,
            &TuneChange::from_request(&request),
            &self.rules,
            self.fallback_q1,
        )
        .map_err(|e| e.to_string())
    }

    /// The candidate designed from `inputs` (in `design_us`) is installed and `info` is
    /// the node's info after it: the answer accepting it. The desk starts the next retune
    /// from it.
    pub fn installed(
        &mut self,
        inputs: DesignInputs,
        info: &AgentInfo,
        design_us: f64,
    ) -> TuneReply {
        self.in_force = inputs;
        self.gains_in_force = info.gains_in_force.clone();
        self.tuning = info.tuning;
        TuneReply {
            accepted: true,
            reason: None,
            joint: self.joint,
            gains_in_force: self.gains_in_force.clone(),
            tuning: self.tuning,
            closed_loop_spectral_radius: Some(info.closed_loop_spectral_radius),
            design_us: Some(design_us),
        }
    }
}
