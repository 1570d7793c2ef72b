//! The arm's model from the configuration and the URDF, for `run` and `gravity`.

use std::collections::BTreeMap;

use anyhow::{Context, anyhow, bail};
use protocol::{JointId, SystemConfig};
use supervisor::ExoModel;

use crate::cli::{GravityArgs, ModelArgs};

/// Loads the configuration, the model and the envelopes of every configured joint.
pub(crate) fn load(
    args: &ModelArgs,
) -> anyhow::Result<(SystemConfig, ExoModel, Vec<protocol::EnvelopeConfig>)> {
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let sup = config
        .supervisor
        .as_ref()
        .ok_or(supervisor::SetupError::NoSupervisorConfig)?;
    let mut joints = Vec::new();
    let mut envelopes = Vec::new();
    for (name, joint) in &config.joints {
        let id: JointId = name
            .parse()
            .with_context(|| format!("[joints.{name}] is not a joint name"))?;
        let envelope = joint
            .envelope
            .ok_or(supervisor::SetupError::NoEnvelope { joint: id })?;
        joints.push(id);
        envelopes.push(envelope);
    }
    let side = config.exoskeleton.side;
    let model = ExoModel::load_side(
        args.urdf.as_deref(),
        side,
        &joints,
        &sup.passive_joint_angles_rad,
    )
    .with_context(|| format!("loading the {} arm's model", side.name()))?;
    Ok((config, model, envelopes))
}

/// `J1=0.3,J2=0.4` into a map; every name must be a joint of the model.
pub(crate) fn parse_pose(text: &str) -> anyhow::Result<BTreeMap<String, f64>> {
    let mut pose = BTreeMap::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (name, value) = part
            .split_once('=')
            .ok_or_else(|| anyhow!("--q: {part:?} is not JOINT=RAD"))?;
        let angle: f64 = value
            .trim()
            .parse()
            .with_context(|| format!("--q: {name}={value}: not a number"))?;
        if !angle.is_finite() {
            bail!("--q: {name} = {angle}: must be finite");
        }
        if pose.insert(name.trim().to_owned(), angle).is_some() {
            bail!("--q: {name} given twice");
        }
    }
    Ok(pose)
}

pub(crate) fn gravity(args: &GravityArgs) -> anyhow::Result<()> {
    let (config, model, _) = load(&args.model)?;
    let mut pose = parse_pose(&args.q)?;
    let mut passive = config
        .supervisor
        .map(|s| s.passive_joint_angles_rad)
        .unwrap_or_default();
    for name in model.arm().joint_names() {
        if passive.contains_key(name)
            && let Some(angle) = pose.remove(name)
        {
            passive.insert(name.clone(), angle);
        }
    }
    let model = ExoModel::new(model.arm().clone(), model.joints(), &passive)?;
    let mut q = Vec::with_capacity(model.joints().len());
    for joint in model.joints() {
        let name = joint.to_string();
        q.push(
            pose.remove(&name)
                .ok_or_else(|| anyhow!("--q: no angle for {name} (need every actuated joint)"))?,
        );
    }
    if let Some(extra) = pose.keys().next() {
        bail!(
            "--q: {extra} is not a joint of the model (joints: {})",
            model.arm().joint_names().join(", ")
        );
    }
    let tau = model.gravity_torques_nm(&q)?;
    if args.json {
        let map: BTreeMap<String, f64> = model
            .joints()
            .iter()
            .map(JointId::to_string)
            .zip(tau.iter().copied())
            .collect();
        println!("{}", serde_json::to_string(&map)?);
    } else {
        println!("joint  q_rad     tau_g_Nm");
        for ((joint, q), t) in model.joints().iter().zip(&q).zip(&tau) {
            println!("{:<6} {q:>8.4}  {t:>9.4}", joint.to_string());
        }
    }
    Ok(())
}
