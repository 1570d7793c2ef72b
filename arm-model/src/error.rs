//! The one error type of the crate. Every variant names the file, joint, link or field
//! at fault, so a bad URDF can be fixed from the message alone.

use std::path::PathBuf;

/// Why a URDF could not be turned into an [`crate::ArmModel`], or why a query was refused.
#[derive(thiserror::Error, Debug)]
pub enum ArmModelError {
    /// The URDF file could not be read.
    #[error("cannot read URDF file {path}: {source}")]
    ReadFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The text is not URDF that `urdf-rs` can parse (bad XML, a missing required element
    /// or attribute, a number that does not parse).
    #[error("cannot parse URDF from {origin}: {source}")]
    Parse {
        /// The file path, or `"<string>"` for text passed in memory.
        origin: String,
        #[source]
        source: urdf_rs::UrdfError,
    },

    #[error("URDF link {link:?} is declared more than once")]
    DuplicateLink { link: String },

    #[error("URDF joint {joint:?} is declared more than once")]
    DuplicateJoint { joint: String },

    /// A joint's `<parent>` or `<child>` names a link that is not declared.
    #[error("joint {joint:?} names {role} link {link:?}, which is not declared")]
    UnknownLink {
        joint: String,
        /// `"parent"` or `"child"`.
        role: &'static str,
        link: String,
    },

    #[error("link {link:?} is the child of more than one joint: {joints:?}")]
    LinkWithTwoParents { link: String, joints: Vec<String> },

    /// The joints must form a tree with a single root link (the fixed base).
    #[error(
        "URDF must have exactly one root link (a link that is no joint's child); found {roots:?}"
    )]
    RootCount { roots: Vec<String> },

    #[error("link {link:?} is not connected to the root link {root:?} (a cycle of joints?)")]
    Disconnected { link: String, root: String },

    /// Only revolute joints (the degrees of freedom) and fixed joints (frames and lumped
    /// masses) are modelled.
    #[error("joint {joint:?} has type {joint_type}; only revolute and fixed joints are supported")]
    UnsupportedJointType { joint: String, joint_type: String },

    /// Two revolute joints hang off the same rigid body: a tree, not a serial chain.
    #[error(
        "not a single serial chain: revolute joints {joints:?} both move relative to the rigid body of link {link:?}"
    )]
    Branching { link: String, joints: Vec<String> },

    /// The chain's revolute joints are not the expected ones, in the expected order.
    #[error(
        "the chain's revolute joints, from the base, are {found:?}; expected exactly {expected:?}"
    )]
    JointSet {
        expected: Vec<String>,
        found: Vec<String>,
    },

    /// A link has a negative (or NaN) mass, or a body moved by a revolute joint has no mass
    /// at all (its mass matrix row would vanish).
    #[error(
        "link {link:?} has mass {mass_kg} kg: every link needs mass >= 0, and the rigid body a revolute joint moves needs mass > 0"
    )]
    NonPositiveMass { link: String, mass_kg: f64 },

    /// The inertia tensor is not that of any physical body.
    #[error("link {link:?}: inertia tensor is not physical: {reason}")]
    InvalidInertia { link: String, reason: String },

    /// A numeric field is missing, NaN or out of its range.
    #[error("{element} {name:?}: field {field} is invalid: {reason}")]
    InvalidField {
        /// `"joint"` or `"link"`.
        element: &'static str,
        name: String,
        /// E.g. `"origin.xyz"`, `"axis"`, `"limit.velocity"`.
        field: &'static str,
        reason: String,
    },

    /// A joint-space slice whose length is not the model's number of joints.
    #[error("{what} has {found} entries; the model has {expected} joints")]
    WrongLength {
        what: &'static str,
        expected: usize,
        found: usize,
    },

    /// `frame_pose` / `point_jacobian` asked for a name that is not a link of the model.
    #[error("unknown frame {frame:?}: not a link of the model")]
    UnknownFrame { frame: String },
}
