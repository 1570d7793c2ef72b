//! The one encoding of every message on the wire: a two-byte envelope followed by the
//! message body in [postcard](https://docs.rs/postcard).
//!
//! ```text
//! byte 0    format version (FORMAT_VERSION, currently 2)
//! byte 1    message kind   (MessageKind as u8)
//! bytes 2.. postcard body of the message struct, fields in declaration order
//! ```
//!
//! **Field order is part of the protocol.** postcard writes struct fields one after the
//! other with no names or tags (integers as varints, `f64` as 8 little-endian bytes,
//! `Option` as a 0/1 byte then the value, enums as a varint variant index). Reordering,
//! adding, removing or retyping a field, or reordering enum variants, changes the bytes:
//! it needs a new [`FORMAT_VERSION`], and the pinned vectors in `tests/wire_format.rs`
//! fail to say so.
//!
//! [`decode`] rejects, each with its own [`WireError`]: an unknown version (naming the
//! version received and expected), a message of another kind, empty or truncated input,
//! trailing bytes, malformed bodies (bad joint id, unknown enum variant, overlong
//! varint), NaN or infinite floats (naming the field), values that must be positive and
//! are not (naming the field), and fault bits that have no name.
//! [`encode`] refuses non-finite floats too, so a sender learns at the source: a sender
//! that has no finite value to report sends a finite stand-in with a fault flag set.
//!
//! Encoding without allocation: [`encode_into`] writes into a caller's slice and
//! [`Encoder`] owns a fixed [`MAX_ENCODED_LEN`]-byte buffer, so a control loop can encode
//! every period without touching the allocator. (Handing the bytes to zenoh still copies
//! them into a zenoh buffer; that is zenoh's allocation, not ours.) [`encode_to_vec`]
//! reuses a `Vec`'s capacity. [`decode`] never allocates: no message holds a `String` or
//! a `Vec`.

use std::fmt;

use serde::Serialize;
use serde::de::DeserializeOwned;
use thiserror::Error;

use crate::agent_to_plant::MotorCommand;
use crate::agent_to_supervisor::JointState;
use crate::faults::Faults;
use crate::operator::OperatorRequest;
use crate::operator_to_agent::TuneRequest;
use crate::plant_to_agent::{InteractionSample, SensorSample};
use crate::plant_truth::JointTruth;
use crate::supervisor_to_agent::{Setpoint, SupervisorCommand};
use crate::supervisor_to_plant::SupervisorTick;

/// The wire format version this build writes and the only one it reads. Version 2 added
/// [`Setpoint::link_inertia_kg_m2`].
pub const FORMAT_VERSION: u8 = 2;

/// Length of the envelope (version byte and kind byte).
pub const HEADER_LEN: usize = 2;

/// An upper bound on the encoded length of any message, envelope included (checked by a
/// test against every message filled with its largest values).
pub const MAX_ENCODED_LEN: usize = 192;

/// What a message is; the second byte of every encoded message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageKind {
    /// [`SensorSample`]: plant (or drive) to agent.
    SensorSample = 1,
    /// [`MotorCommand`]: agent to plant (or drive).
    MotorCommand = 2,
    /// [`Setpoint`]: supervisor to agent.
    Setpoint = 3,
    /// [`SupervisorCommand`]: supervisor to agents (e-stop, reset, protective stop).
    SupervisorCommand = 4,
    /// [`JointState`]: agent to supervisor.
    JointState = 5,
    /// [`JointTruth`]: plant ground truth, for evaluation.
    JointTruth = 6,
    /// [`SupervisorTick`]: supervisor to plant, lockstep only.
    SupervisorTick = 7,
    /// [`OperatorRequest`]: operator tool to supervisor (query payload).
    OperatorRequest = 8,
    /// [`TuneRequest`]: operator tool to one agent (query payload on `<joint>/tune`).
    TuneRequest = 9,
    /// [`InteractionSample`]: plant (a handle force sensor) to agent.
    InteractionSample = 10,
}

impl MessageKind {
    pub const ALL: [MessageKind; 10] = [
        MessageKind::SensorSample,
        MessageKind::MotorCommand,
        MessageKind::Setpoint,
        MessageKind::SupervisorCommand,
        MessageKind::JointState,
        MessageKind::JointTruth,
        MessageKind::SupervisorTick,
        MessageKind::OperatorRequest,
        MessageKind::TuneRequest,
        MessageKind::InteractionSample,
    ];

    /// The kind with this tag byte.
    pub fn from_tag(tag: u8) -> Option<MessageKind> {
        Self::ALL.into_iter().find(|kind| *kind as u8 == tag)
    }

    /// The tag byte.
    pub const fn tag(self) -> u8 {
        self as u8
    }

    pub const fn name(self) -> &'static str {
        match self {
            MessageKind::SensorSample => "SensorSample",
            MessageKind::MotorCommand => "MotorCommand",
            MessageKind::Setpoint => "Setpoint",
            MessageKind::SupervisorCommand => "SupervisorCommand",
            MessageKind::JointState => "JointState",
            MessageKind::JointTruth => "JointTruth",
            MessageKind::SupervisorTick => "SupervisorTick",
            MessageKind::OperatorRequest => "OperatorRequest",
            MessageKind::TuneRequest => "TuneRequest",
            MessageKind::InteractionSample => "InteractionSample",
        }
    }
}

impl fmt::Display for MessageKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Why bytes could not be decoded, or a message could not be encoded.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WireError {
    #[error("unsupported wire format version {got}: this build reads version {expected}")]
    UnsupportedVersion { got: u8, expected: u8 },
    #[error("expected a {expected} message, got {}", describe_tag(*.got))]
    WrongKind { expected: MessageKind, got: u8 },
    #[error("unknown message kind tag {0}")]
    UnknownKind(u8),
    #[error("truncated {kind} message ({len} bytes)")]
    Truncated { kind: MessageKind, len: usize },
    #[error("empty or truncated envelope ({len} bytes, the header alone is {HEADER_LEN})")]
    TruncatedHeader { len: usize },
    #[error("{count} trailing byte(s) after a complete {kind} message")]
    TrailingBytes { kind: MessageKind, count: usize },
    #[error("{kind}.{field} = {value}: must be finite")]
    NonFinite {
        kind: MessageKind,
        field: &'static str,
        value: f64,
    },
    #[error("{kind}.{field} = {value}: must be greater than zero")]
    NotPositive {
        kind: MessageKind,
        field: &'static str,
        value: f64,
    },
    #[error("{kind}.{field}: fault bits {bits:#x} have no name in this protocol version")]
    UnknownFaultBits {
        kind: MessageKind,
        field: &'static str,
        bits: u32,
    },
    #[error("malformed {kind} message: {source}")]
    Malformed {
        kind: MessageKind,
        #[source]
        source: postcard::Error,
    },
    #[error("a {capacity}-byte buffer is too small for this {kind} message")]
    BufferTooSmall { kind: MessageKind, capacity: usize },
}

fn describe_tag(tag: u8) -> String {
    match MessageKind::from_tag(tag) {
        Some(kind) => format!("a {kind} message"),
        None => format!("unknown kind tag {tag}"),
    }
}

mod sealed {
    pub trait Sealed {}
}

/// A message of the wire format. Implemented by the message structs of this crate only.
pub trait WireMessage: Serialize + DeserializeOwned + sealed::Sealed {
    /// The kind byte written in the envelope.
    const KIND: MessageKind;

    /// The checks postcard cannot make: every float finite, every fault bit named. Run by
    /// [`encode`] and [`decode`]; the first bad field is reported by name.
    fn validate(&self) -> Result<(), WireError>;
}

macro_rules! wire_message {
    ($ty:ty, $kind:expr) => {
        impl sealed::Sealed for $ty {}
        impl WireMessage for $ty {
            const KIND: MessageKind = $kind;
            fn validate(&self) -> Result<(), WireError> {
                <$ty>::validate_fields(self)
            }
        }
    };
}

wire_message!(SensorSample, MessageKind::SensorSample);
wire_message!(MotorCommand, MessageKind::MotorCommand);
wire_message!(Setpoint, MessageKind::Setpoint);
wire_message!(SupervisorCommand, MessageKind::SupervisorCommand);
wire_message!(JointState, MessageKind::JointState);
wire_message!(JointTruth, MessageKind::JointTruth);
wire_message!(SupervisorTick, MessageKind::SupervisorTick);
wire_message!(OperatorRequest, MessageKind::OperatorRequest);
wire_message!(TuneRequest, MessageKind::TuneRequest);
wire_message!(InteractionSample, MessageKind::InteractionSample);

/// Checks that each named value is finite; used by the messages' `validate_fields`.
pub(crate) fn check_finite(
    kind: MessageKind,
    fields: &[(&'static str, f64)],
) -> Result<(), WireError> {
    match fields.iter().find(|(_, value)| !value.is_finite()) {
        Some(&(field, value)) => Err(WireError::NonFinite { kind, field, value }),
        None => Ok(()),
    }
}

/// Checks that a fault set has only named bits.
pub(crate) fn check_faults(
    kind: MessageKind,
    field: &'static str,
    faults: Faults,
) -> Result<(), WireError> {
    match faults.unknown_bits() {
        0 => Ok(()),
        bits => Err(WireError::UnknownFaultBits { kind, field, bits }),
    }
}

/// Encodes `msg` into `buf` and returns the encoded bytes (a prefix of `buf`). Does not
/// allocate. A buffer of [`MAX_ENCODED_LEN`] bytes always suffices.
pub fn encode_into<'b, T: WireMessage>(msg: &T, buf: &'b mut [u8]) -> Result<&'b [u8], WireError> {
    msg.validate()?;
    let capacity = buf.len();
    let too_small = WireError::BufferTooSmall {
        kind: T::KIND,
        capacity,
    };
    let (header, body) = match buf.split_at_mut_checked(HEADER_LEN) {
        Some(parts) => parts,
        None => return Err(too_small),
    };
    header[0] = FORMAT_VERSION;
    header[1] = T::KIND.tag();
    let body_len = match postcard::to_slice(msg, body) {
        Ok(written) => written.len(),
        Err(postcard::Error::SerializeBufferFull) => return Err(too_small),
        Err(source) => {
            return Err(WireError::Malformed {
                kind: T::KIND,
                source,
            });
        }
    };
    Ok(&buf[..HEADER_LEN + body_len])
}

/// Encodes `msg` into `out`, replacing its contents. Allocates only if `out` has less
/// than [`MAX_ENCODED_LEN`] bytes of capacity, so a `Vec::with_capacity(MAX_ENCODED_LEN)`
/// reused every period never allocates.
pub fn encode_to_vec<T: WireMessage>(msg: &T, out: &mut Vec<u8>) -> Result<(), WireError> {
    let mut scratch = [0u8; MAX_ENCODED_LEN];
    let bytes = encode_into(msg, &mut scratch)?;
    out.clear();
    out.extend_from_slice(bytes);
    Ok(())
}

/// Encodes `msg` into a new `Vec` (allocates; for code outside the control loop).
pub fn encode<T: WireMessage>(msg: &T) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::with_capacity(MAX_ENCODED_LEN);
    encode_to_vec(msg, &mut out)?;
    Ok(out)
}

/// A fixed buffer for encoding in a loop without allocating:
/// `publisher.put(encoder.encode(&command)?)`.
#[derive(Debug, Clone)]
pub struct Encoder {
    buf: [u8; MAX_ENCODED_LEN],
}

impl Default for Encoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Encoder {
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_ENCODED_LEN],
        }
    }

    /// Encodes `msg`; the bytes are valid until the next call.
    pub fn encode<T: WireMessage>(&mut self, msg: &T) -> Result<&[u8], WireError> {
        encode_into(msg, &mut self.buf)
    }
}

/// Checks the envelope and returns the kind of message the bytes claim to hold, so a
/// subscriber on a wildcard key can dispatch before decoding.
pub fn peek_kind(bytes: &[u8]) -> Result<MessageKind, WireError> {
    let (version, tag) = match bytes {
        [] => return Err(WireError::TruncatedHeader { len: 0 }),
        [version] => {
            check_version(*version)?;
            return Err(WireError::TruncatedHeader { len: 1 });
        }
        [version, tag, ..] => (*version, *tag),
    };
    check_version(version)?;
    MessageKind::from_tag(tag).ok_or(WireError::UnknownKind(tag))
}

fn check_version(version: u8) -> Result<(), WireError> {
    if version == FORMAT_VERSION {
        Ok(())
    } else {
        Err(WireError::UnsupportedVersion {
            got: version,
            expected: FORMAT_VERSION,
        })
    }
}

/// Decodes one message of type `T` that must fill `bytes` exactly. Never panics, never
/// allocates; see the module documentation for what is rejected.
pub fn decode<T: WireMessage>(bytes: &[u8]) -> Result<T, WireError> {
    let (version, tag, body) = match bytes {
        [] => return Err(WireError::TruncatedHeader { len: 0 }),
        [version] => {
            check_version(*version)?;
            return Err(WireError::TruncatedHeader { len: 1 });
        }
        [version, tag, body @ ..] => (*version, *tag, body),
    };
    check_version(version)?;
    if tag != T::KIND.tag() {
        return Err(WireError::WrongKind {
            expected: T::KIND,
            got: tag,
        });
    }
    let (msg, rest) = postcard::take_from_bytes::<T>(body).map_err(|source| match source {
        postcard::Error::DeserializeUnexpectedEnd => WireError::Truncated {
            kind: T::KIND,
            len: bytes.len(),
        },
        source => WireError::Malformed {
            kind: T::KIND,
            source,
        },
    })?;
    if !rest.is_empty() {
        return Err(WireError::TrailingBytes {
            kind: T::KIND,
            count: rest.len(),
        });
    }
    msg.validate()?;
    Ok(msg)
}

/// Any message of the wire format, for tools and logs that take whatever arrives.
#[derive(Debug, Clone, PartialEq)]
pub enum AnyMessage {
    SensorSample(SensorSample),
    MotorCommand(MotorCommand),
    Setpoint(Setpoint),
    SupervisorCommand(SupervisorCommand),
    JointState(JointState),
    JointTruth(JointTruth),
    SupervisorTick(SupervisorTick),
    OperatorRequest(OperatorRequest),
    TuneRequest(TuneRequest),
    InteractionSample(InteractionSample),
}

impl AnyMessage {
    pub fn kind(&self) -> MessageKind {
        match self {
            AnyMessage::SensorSample(_) => MessageKind::SensorSample,
            AnyMessage::MotorCommand(_) => MessageKind::MotorCommand,
            AnyMessage::Setpoint(_) => MessageKind::Setpoint,
            AnyMessage::SupervisorCommand(_) => MessageKind::SupervisorCommand,
            AnyMessage::JointState(_) => MessageKind::JointState,
            AnyMessage::JointTruth(_) => MessageKind::JointTruth,
            AnyMessage::SupervisorTick(_) => MessageKind::SupervisorTick,
            AnyMessage::OperatorRequest(_) => MessageKind::OperatorRequest,
            AnyMessage::TuneRequest(_) => MessageKind::TuneRequest,
            AnyMessage::InteractionSample(_) => MessageKind::InteractionSample,
        }
    }

    /// The message as JSON (joint names, fault names), for tools.
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        match self {
            AnyMessage::SensorSample(m) => serde_json::to_string(m),
            AnyMessage::MotorCommand(m) => serde_json::to_string(m),
            AnyMessage::Setpoint(m) => serde_json::to_string(m),
            AnyMessage::SupervisorCommand(m) => serde_json::to_string(m),
            AnyMessage::JointState(m) => serde_json::to_string(m),
            AnyMessage::JointTruth(m) => serde_json::to_string(m),
            AnyMessage::SupervisorTick(m) => serde_json::to_string(m),
            AnyMessage::OperatorRequest(m) => serde_json::to_string(m),
            AnyMessage::TuneRequest(m) => serde_json::to_string(m),
            AnyMessage::InteractionSample(m) => serde_json::to_string(m),
        }
    }
}

/// Decodes whichever message the envelope names.
pub fn decode_any(bytes: &[u8]) -> Result<AnyMessage, WireError> {
    Ok(match peek_kind(bytes)? {
        MessageKind::SensorSample => AnyMessage::SensorSample(decode(bytes)?),
        MessageKind::MotorCommand => AnyMessage::MotorCommand(decode(bytes)?),
        MessageKind::Setpoint => AnyMessage::Setpoint(decode(bytes)?),
        MessageKind::SupervisorCommand => AnyMessage::SupervisorCommand(decode(bytes)?),
        MessageKind::JointState => AnyMessage::JointState(decode(bytes)?),
        MessageKind::JointTruth => AnyMessage::JointTruth(decode(bytes)?),
        MessageKind::SupervisorTick => AnyMessage::SupervisorTick(decode(bytes)?),
        MessageKind::OperatorRequest => AnyMessage::OperatorRequest(decode(bytes)?),
        MessageKind::TuneRequest => AnyMessage::TuneRequest(decode(bytes)?),
        MessageKind::InteractionSample => AnyMessage::InteractionSample(decode(bytes)?),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn kinds_round_trip_their_tags() {
        for kind in MessageKind::ALL {
            assert_eq!(MessageKind::from_tag(kind.tag()), Some(kind));
        }
        assert_eq!(MessageKind::from_tag(0), None);
        assert_eq!(MessageKind::from_tag(11), None);
        // Kinds are only ever appended: the existing tags keep their numbers.
        assert_eq!(MessageKind::OperatorRequest.tag(), 8);
        assert_eq!(MessageKind::TuneRequest.tag(), 9);
        assert_eq!(MessageKind::InteractionSample.tag(), 10);
    }

    #[test]
    fn error_messages_name_what_went_wrong() {
        let e = WireError::UnsupportedVersion {
            got: 2,
            expected: 1,
        };
        assert_eq!(
            e.to_string(),
            "unsupported wire format version 2: this build reads version 1"
        );
        let e = WireError::WrongKind {
            expected: MessageKind::SensorSample,
            got: 2,
        };
        assert_eq!(
            e.to_string(),
            "expected a SensorSample message, got a MotorCommand message"
        );
        let e = WireError::WrongKind {
            expected: MessageKind::SensorSample,
            got: 99,
        };
        assert_eq!(
            e.to_string(),
            "expected a SensorSample message, got unknown kind tag 99"
        );
        let e = WireError::NonFinite {
            kind: MessageKind::SensorSample,
            field: "tau_s_nm",
            value: f64::NAN,
        };
        assert_eq!(e.to_string(), "SensorSample.tau_s_nm = NaN: must be finite");
    }
}
