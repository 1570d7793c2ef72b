//! URDF -> serial chain of rigid bodies.
//!
//! The URDF is a tree of links. Fixed joints do not move anything, so every link reached
//! through fixed joints only is welded to the nearest revolute joint's child link (or to
//! the base): that group is one rigid *body*. The bodies joined by the revolute joints
//! must form a single chain from the base. Each body's mass, centre of mass and inertia
//! are the lumped sum of its links', expressed in the frame of the link that the revolute
//! joint moves (the URDF joint frame, so the joint axis passes through its origin).

use std::collections::{HashMap, HashSet, VecDeque};

use nalgebra::{Isometry3, Matrix3, SymmetricEigen, Translation3, Unit, UnitQuaternion, Vector3};

use crate::{ArmModelError, JointLimits};

/// One moving rigid body: the child of a revolute joint plus everything welded to it.
#[derive(Debug, Clone)]
pub(crate) struct Body {
    pub joint_name: String,
    /// The revolute joint's child link, whose frame is the body frame.
    pub link_name: String,
    /// Parent body frame -> this body frame with the joint at zero.
    pub parent_from_body_at_zero: Isometry3<f64>,
    /// Joint axis, unit length, in the body frame (also in the joint frame: they coincide).
    pub axis: Unit<Vector3<f64>>,
    pub mass_kg: f64,
    /// Centre of mass, body frame.
    pub com_m: Vector3<f64>,
    /// Rotational inertia about the centre of mass, body axes.
    pub inertia_com_kg_m2: Matrix3<f64>,
    pub limits: JointLimits,
}

/// Where a link's frame is: on which body (0 = the fixed base, i + 1 = `bodies[i]`) and
/// how it sits in that body's frame.
#[derive(Debug, Clone)]
pub(crate) struct Frame {
    pub body: usize,
    pub body_from_frame: Isometry3<f64>,
}

#[derive(Debug, Clone)]
pub(crate) struct Chain {
    pub bodies: Vec<Body>,
    pub frames: HashMap<String, Frame>,
    pub contact_points: Vec<String>,
}

/// Running sums for lumping several links into one body: mass, first moment and
/// rotational inertia about the body origin, all in body coordinates.
#[derive(Debug, Clone, Copy)]
struct MassSum {
    mass_kg: f64,
    first_moment_kg_m: Vector3<f64>,
    inertia_origin_kg_m2: Matrix3<f64>,
}

impl MassSum {
    fn zero() -> Self {
        Self {
            mass_kg: 0.0,
            first_moment_kg_m: Vector3::zeros(),
            inertia_origin_kg_m2: Matrix3::zeros(),
        }
    }

    fn add(&mut self, mass_kg: f64, com_m: Vector3<f64>, inertia_com_kg_m2: Matrix3<f64>) {
        self.mass_kg += mass_kg;
        self.first_moment_kg_m += com_m * mass_kg;
        self.inertia_origin_kg_m2 += inertia_com_kg_m2 + parallel_axis(mass_kg, &com_m);
    }

    /// (com, inertia about the com); a massless body gets its inertia about the origin.
    fn com_and_inertia(&self) -> (Vector3<f64>, Matrix3<f64>) {
        if self.mass_kg > 0.0 {
            let com = self.first_moment_kg_m / self.mass_kg;
            (
                com,
                self.inertia_origin_kg_m2 - parallel_axis(self.mass_kg, &com),
            )
        } else {
            (Vector3::zeros(), self.inertia_origin_kg_m2)
        }
    }
}

/// Steiner term: inertia of a point mass `m` at `r` about the origin.
pub(crate) fn parallel_axis(mass_kg: f64, r_m: &Vector3<f64>) -> Matrix3<f64> {
    (Matrix3::identity() * r_m.norm_squared() - r_m * r_m.transpose()) * mass_kg
}

fn invalid(
    element: &'static str,
    name: &str,
    field: &'static str,
    reason: String,
) -> ArmModelError {
    ArmModelError::InvalidField {
        element,
        name: name.to_owned(),
        field,
        reason,
    }
}

fn finite3(
    v: &[f64; 3],
    element: &'static str,
    name: &str,
    field: &'static str,
) -> Result<Vector3<f64>, ArmModelError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Vector3::new(v[0], v[1], v[2]))
    } else {
        Err(invalid(
            element,
            name,
            field,
            format!("{v:?} is not finite"),
        ))
    }
}

/// URDF `<origin xyz rpy>`: translate, then rotate by fixed-axis roll (x), pitch (y),
/// yaw (z), i.e. R = Rz(yaw) Ry(pitch) Rx(roll), which is nalgebra's `from_euler_angles`.
fn pose(
    origin: &urdf_rs::Pose,
    element: &'static str,
    name: &str,
    xyz_field: &'static str,
    rpy_field: &'static str,
) -> Result<Isometry3<f64>, ArmModelError> {
    let xyz = finite3(&origin.xyz, element, name, xyz_field)?;
    let rpy = finite3(&origin.rpy, element, name, rpy_field)?;
    Ok(Isometry3::from_parts(
        Translation3::from(xyz),
        UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z),
    ))
}

fn axis(joint: &urdf_rs::Joint) -> Result<Unit<Vector3<f64>>, ArmModelError> {
    let v = finite3(&joint.axis.xyz, "joint", &joint.name, "axis")?;
    // A tiny axis would be normalised into noise: demand a clearly nonzero direction.
    Unit::try_new(v, 1e-9).ok_or_else(|| {
        invalid(
            "joint",
            &joint.name,
            "axis",
            format!("{:?} has zero length", joint.axis.xyz.0),
        )
    })
}

fn limits(joint: &urdf_rs::Joint) -> Result<JointLimits, ArmModelError> {
    let l = &joint.limit;
    let name = joint.name.as_str();
    // Infinite position limits are URDF 1.2's "no limit"; NaN is never meaningful.
    if l.lower.is_nan() || l.upper.is_nan() || l.lower >= l.upper {
        return Err(invalid(
            "joint",
            name,
            "limit.lower/limit.upper",
            format!(
                "need lower < upper, got lower = {} and upper = {} (a revolute joint needs a <limit> element)",
                l.lower, l.upper
            ),
        ));
    }
    if l.velocity.is_nan() || l.velocity <= 0.0 {
        return Err(invalid(
            "joint",
            name,
            "limit.velocity",
            format!("need > 0 rad/s, got {}", l.velocity),
        ));
    }
    if l.effort.is_nan() || l.effort < 0.0 {
        return Err(invalid(
            "joint",
            name,
            "limit.effort",
            format!("need >= 0 Nm (0 = passive joint), got {}", l.effort),
        ));
    }
    Ok(JointLimits {
        lower_rad: l.lower,
        upper_rad: l.upper,
        velocity_rad_per_s: l.velocity,
        effort_nm: l.effort,
    })
}

/// Mass, centre of mass (link frame) and inertia about the centre of mass (link axes).
fn link_inertial(link: &urdf_rs::Link) -> Result<(f64, Vector3<f64>, Matrix3<f64>), ArmModelError> {
    let inertial = &link.inertial;
    let mass_kg = inertial.mass.value;
    // NaN fails both tests, so it is rejected too.
    if !(mass_kg.is_finite() && mass_kg >= 0.0) {
        return Err(ArmModelError::NonPositiveMass {
            link: link.name.clone(),
            mass_kg,
        });
    }
    let link_from_inertial = pose(
        &inertial.origin,
        "link",
        &link.name,
        "inertial.origin.xyz",
        "inertial.origin.rpy",
    )?;
    let i = &inertial.inertia;
    let tensor = Matrix3::new(
        i.ixx, i.ixy, i.ixz, //
        i.ixy, i.iyy, i.iyz, //
        i.ixz, i.iyz, i.izz,
    );
    if tensor.iter().any(|x| !x.is_finite()) {
        return Err(invalid(
            "link",
            &link.name,
            "inertial.inertia",
            "an entry is not finite".to_owned(),
        ));
    }
    check_physical_inertia(&link.name, &tensor)?;
    let rotation = link_from_inertial.rotation.to_rotation_matrix();
    let inertia_com = rotation.matrix() * tensor * rotation.matrix().transpose();
    Ok((mass_kg, link_from_inertial.translation.vector, inertia_com))
}

/// Principal moments must be >= 0 and satisfy the triangle inequality
/// (I1 + I2 >= I3): otherwise no mass distribution has this tensor, and the mass matrix
/// could lose positive definiteness.
fn check_physical_inertia(link: &str, tensor: &Matrix3<f64>) -> Result<(), ArmModelError> {
    let mut moments: Vec<f64> = SymmetricEigen::new(*tensor)
        .eigenvalues
        .iter()
        .copied()
        .collect();
    moments.sort_by(f64::total_cmp);
    // Relative tolerance: URDF numbers are written with few digits.
    let tolerance = 1e-9 * moments.iter().map(|m| m.abs()).sum::<f64>() + 1e-15;
    let (smallest, middle, largest) = (moments[0], moments[1], moments[2]);
    if smallest < -tolerance {
        return Err(ArmModelError::InvalidInertia {
            link: link.to_owned(),
            reason: format!("negative principal moment {smallest} kg m^2"),
        });
    }
    if smallest + middle < largest - tolerance {
        return Err(ArmModelError::InvalidInertia {
            link: link.to_owned(),
            reason: format!(
                "principal moments {moments:?} kg m^2 break the triangle inequality I1 + I2 >= I3"
            ),
        });
    }
    Ok(())
}

/// Builds the chain and checks that its revolute joints are exactly `expected_joints`,
/// in order from the base.
pub(crate) fn build_chain(
    robot: &urdf_rs::Robot,
    expected_joints: &[&str],
) -> Result<Chain, ArmModelError> {
    let mut link_index: HashMap<&str, usize> = HashMap::new();
    for (i, link) in robot.links.iter().enumerate() {
        if link_index.insert(link.name.as_str(), i).is_some() {
            return Err(ArmModelError::DuplicateLink {
                link: link.name.clone(),
            });
        }
    }

    let mut joint_names_seen: HashSet<&str> = HashSet::new();
    let mut parent_joint_of_link: Vec<Option<usize>> = vec![None; robot.links.len()];
    let mut child_joints_of_link: Vec<Vec<usize>> = vec![Vec::new(); robot.links.len()];
    let mut joint_child_link: Vec<usize> = Vec::with_capacity(robot.joints.len());
    for (ji, joint) in robot.joints.iter().enumerate() {
        if !joint_names_seen.insert(joint.name.as_str()) {
            return Err(ArmModelError::DuplicateJoint {
                joint: joint.name.clone(),
            });
        }
        match joint.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Fixed => {}
            ref other => {
                return Err(ArmModelError::UnsupportedJointType {
                    joint: joint.name.clone(),
                    joint_type: format!("{other:?}").to_lowercase(),
                });
            }
        }
        let find = |role: &'static str, link: &str| {
            link_index
                .get(link)
                .copied()
                .ok_or_else(|| ArmModelError::UnknownLink {
                    joint: joint.name.clone(),
                    role,
                    link: link.to_owned(),
                })
        };
        let parent = find("parent", &joint.parent.link)?;
        let child = find("child", &joint.child.link)?;
        if let Some(previous) = parent_joint_of_link[child] {
            return Err(ArmModelError::LinkWithTwoParents {
                link: joint.child.link.clone(),
                joints: vec![robot.joints[previous].name.clone(), joint.name.clone()],
            });
        }
        parent_joint_of_link[child] = Some(ji);
        child_joints_of_link[parent].push(ji);
        joint_child_link.push(child);
    }

    let roots: Vec<usize> = (0..robot.links.len())
        .filter(|&l| parent_joint_of_link[l].is_none())
        .collect();
    let root = match roots.as_slice() {
        [root] => *root,
        _ => {
            return Err(ArmModelError::RootCount {
                roots: roots.iter().map(|&l| robot.links[l].name.clone()).collect(),
            });
        }
    };

    // Breadth-first from the root. Each body may have only one revolute child, so bodies
    // are created in chain order: body k + 1 can only be found from body k.
    let mut link_frame: Vec<Option<Frame>> = vec![None; robot.links.len()];
    link_frame[root] = Some(Frame {
        body: 0,
        body_from_frame: Isometry3::identity(),
    });
    let mut body_link = vec![root];
    let mut revolute_child_of_body: Vec<Option<usize>> = vec![None];
    let mut bodies: Vec<Body> = Vec::new();
    let mut queue = VecDeque::from([root]);
    while let Some(link) = queue.pop_front() {
        let Some(frame) = link_frame[link].clone() else {
            continue;
        };
        for &ji in &child_joints_of_link[link] {
            let joint = &robot.joints[ji];
            let child = joint_child_link[ji];
            let parent_from_joint = pose(
                &joint.origin,
                "joint",
                &joint.name,
                "origin.xyz",
                "origin.rpy",
            )?;
            let body_from_joint = frame.body_from_frame * parent_from_joint;
            if joint.joint_type == urdf_rs::JointType::Fixed {
                link_frame[child] = Some(Frame {
                    body: frame.body,
                    body_from_frame: body_from_joint,
                });
            } else {
                if let Some(previous) = revolute_child_of_body[frame.body] {
                    return Err(ArmModelError::Branching {
                        link: robot.links[body_link[frame.body]].name.clone(),
                        joints: vec![robot.joints[previous].name.clone(), joint.name.clone()],
                    });
                }
                revolute_child_of_body[frame.body] = Some(ji);
                debug_assert_eq!(frame.body, bodies.len(), "bodies are found in chain order");
                bodies.push(Body {
                    joint_name: joint.name.clone(),
                    link_name: joint.child.link.clone(),
                    parent_from_body_at_zero: body_from_joint,
                    axis: axis(joint)?,
                    mass_kg: 0.0,
                    com_m: Vector3::zeros(),
                    inertia_com_kg_m2: Matrix3::zeros(),
                    limits: limits(joint)?,
                });
                body_link.push(child);
                revolute_child_of_body.push(None);
                link_frame[child] = Some(Frame {
                    body: bodies.len(),
                    body_from_frame: Isometry3::identity(),
                });
            }
            queue.push_back(child);
        }
    }

    let mut frames: HashMap<String, Frame> = HashMap::with_capacity(robot.links.len());
    for (l, frame) in link_frame.iter().enumerate() {
        let Some(frame) = frame else {
            return Err(ArmModelError::Disconnected {
                link: robot.links[l].name.clone(),
                root: robot.links[root].name.clone(),
            });
        };
        frames.insert(robot.links[l].name.clone(), frame.clone());
    }

    let found: Vec<&str> = bodies.iter().map(|b| b.joint_name.as_str()).collect();
    if found != expected_joints {
        return Err(ArmModelError::JointSet {
            expected: expected_joints.iter().map(|s| (*s).to_owned()).collect(),
            found: found.iter().map(|s| (*s).to_owned()).collect(),
        });
    }

    // Lump the links' inertials into their bodies (the base's sum is computed but unused:
    // the base does not move).
    let mut sums = vec![MassSum::zero(); bodies.len() + 1];
    let mut link_mass_kg = vec![0.0; robot.links.len()];
    for (l, link) in robot.links.iter().enumerate() {
        let (mass_kg, com_link, inertia_link) = link_inertial(link)?;
        link_mass_kg[l] = mass_kg;
        if let Some(frame) = &link_frame[l] {
            let rotation = frame.body_from_frame.rotation.to_rotation_matrix();
            let com_body = frame
                .body_from_frame
                .transform_point(&com_link.into())
                .coords;
            let inertia_body = rotation.matrix() * inertia_link * rotation.matrix().transpose();
            sums[frame.body].add(mass_kg, com_body, inertia_body);
        }
    }
    for (b, body) in bodies.iter_mut().enumerate() {
        let sum = &sums[b + 1];
        if sum.mass_kg.is_nan() || sum.mass_kg <= 0.0 {
            return Err(ArmModelError::NonPositiveMass {
                link: body.link_name.clone(),
                mass_kg: sum.mass_kg,
            });
        }
        let (com, inertia) = sum.com_and_inertia();
        body.mass_kg = sum.mass_kg;
        body.com_m = com;
        // Lumping in floating point leaves asymmetry of order 1e-18: symmetrise.
        body.inertia_com_kg_m2 = (inertia + inertia.transpose()) * 0.5;
    }

    // Contact points: massless leaf frames on fixed joints, in chain order then in
    // document order.
    let mut contacts: Vec<(usize, usize, String)> = Vec::new();
    for (l, link) in robot.links.iter().enumerate() {
        let Some(ji) = parent_joint_of_link[l] else {
            continue;
        };
        let is_fixed = robot.joints[ji].joint_type == urdf_rs::JointType::Fixed;
        if is_fixed && child_joints_of_link[l].is_empty() && link_mass_kg[l] == 0.0 {
            let body = link_frame[l].as_ref().map_or(0, |f| f.body);
            contacts.push((body, ji, link.name.clone()));
        }
    }
    contacts.sort();
    Ok(Chain {
        bodies,
        frames,
        contact_points: contacts.into_iter().map(|(_, _, name)| name).collect(),
    })
}
