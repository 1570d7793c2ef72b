//! The Zenoh quality of service of every kind of traffic, chosen in one place.
//!
//! | traffic | priority | congestion | express | why |
//! |---|---|---|---|---|
//! | [`Traffic::Control`] real time: sensor samples, motor commands, setpoints | RealTime | Drop | no | the loop must never block on the network; a late sample is worthless and the receiver counts the gap (seq) |
//! | [`Traffic::Control`] lockstep | RealTime | Block | no | the plant waits for every command anyway; a dropped sample would break bit-for-bit repeatability |
//! | [`Traffic::SafetyCommand`] real time: e-stop, reset, protective stop | InteractiveHigh | Block | yes | must not be lost; one below RealTime so a blocking put cannot stall the Drop control queue (zenoh #2584) |
//! | [`Traffic::SafetyCommand`] lockstep | RealTime | Block | yes | in the control traffic's own queue, so a stop reaches an agent before the setpoints and samples that follow it (a lower priority may be overtaken by them, and the stop would land ticks late) |
//! | [`Traffic::Telemetry`]: joint state, JSON status | DataLow | Drop | no | for people and logs; may batch and be lost under load |
//! | [`Traffic::Truth`] real time / lockstep | Data | Drop / Block | no | evaluation data: complete in lockstep, never slows a real-time plant |
//!
//! Express sends each message in a batch of its own; several express puts per tick need
//! a RealTime queue deeper than zenoh's default two batches, which [`crate::session`]
//! configures. Control traffic is not express: measured with `exo-lab bench-loop`
//! (4 joints, 1 kHz, two pairs of 30 s runs, load < 1), without express the loop was as
//! fast (p50/p99/p99.9 332/492/625 and 298/462/606 us against 304/484/673 and
//! 335/499/641 with it) and late less often (agents' late periods 24 and 19 against 67
//! and 46; plant ticks without their command in time 44 and 28 against 63 and 56): with
//! nothing else queued, zenoh sends a lone message at once anyway. Reliability is
//! zenoh's default (reliable).

use protocol::Pacing;
pub use protocol::node::Traffic;
use zenoh::Session;
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};

/// The QoS of one publisher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PublisherQos {
    pub priority: Priority,
    pub congestion_control: CongestionControl,
    pub express: bool,
}

/// Control and truth traffic may be dropped in real time (a late sample is worthless),
/// never in lockstep (the plant waits for every command anyway).
const fn congestion_control(pacing: Pacing) -> CongestionControl {
    match pacing {
        Pacing::RealTime => CongestionControl::Drop,
        Pacing::Lockstep => CongestionControl::Block,
    }
}

/// Zenoh sends a higher priority first and keeps order only within one, so in lockstep,
/// where the ticks follow causally from the setpoints, a stop shares the control queue;
/// in real time it stays below it, where a blocking put must not stall the Drop queue.
const fn safety_priority(pacing: Pacing) -> Priority {
    match pacing {
        Pacing::RealTime => Priority::InteractiveHigh,
        Pacing::Lockstep => Priority::RealTime,
    }
}

/// The QoS of `traffic` under `pacing` (see the table in the module documentation).
pub const fn publisher_qos(traffic: Traffic, pacing: Pacing) -> PublisherQos {
    match traffic {
        Traffic::Control => PublisherQos {
            priority: Priority::RealTime,
            congestion_control: congestion_control(pacing),
            express: false,
        },
        Traffic::SafetyCommand => PublisherQos {
            priority: safety_priority(pacing),
            congestion_control: CongestionControl::Block,
            express: true,
        },
        Traffic::Telemetry => PublisherQos {
            priority: Priority::DataLow,
            congestion_control: CongestionControl::Drop,
            express: false,
        },
        Traffic::Truth => PublisherQos {
            priority: Priority::Data,
            congestion_control: congestion_control(pacing),
            express: false,
        },
    }
}

/// Samples the sensor queue holds before the transport waits for the agent (only reached
/// if the loop has stalled; in real time the loop skips to the newest sample anyway).
pub const SENSOR_QUEUE_DEPTH: usize = 64;

/// Encoding announced with postcard wire messages: `application/octet-stream` with the
/// schema `rehabexos-wire-v2`, so tools can tell them from other binary payloads.
pub fn wire_encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(WIRE_SCHEMA)
}

/// The schema part of [`wire_encoding`].
pub const WIRE_SCHEMA: &str = "rehabexos-wire-v2";

/// Encoding of the JSON status and queryable replies, so the REST plugin shows text.
pub fn json_encoding() -> Encoding {
    Encoding::APPLICATION_JSON
}

/// Environment variable for measuring the choice of express (`exo-lab bench-loop
/// --env REHABEXOS_CONTROL_EXPRESS=1`): `1` sends [`Traffic::Control`] express, `0`
/// not; unset or anything else keeps the table above.
pub const CONTROL_EXPRESS_ENV: &str = "REHABEXOS_CONTROL_EXPRESS";

/// `qos` of `traffic` with the [`CONTROL_EXPRESS_ENV`] override applied (`value`: the
/// variable's): only control traffic is touched.
pub fn with_express_override(
    traffic: Traffic,
    qos: PublisherQos,
    value: Option<&str>,
) -> PublisherQos {
    if traffic != Traffic::Control {
        return qos;
    }
    let express = match value {
        Some("1") => true,
        Some("0") => false,
        _ => qos.express,
    };
    PublisherQos { express, ..qos }
}

/// Declares a publisher on `key` with the QoS of `traffic` under `pacing` and this
/// encoding.
pub fn declare_publisher(
    session: &Session,
    key: String,
    traffic: Traffic,
    pacing: Pacing,
    encoding: Encoding,
) -> zenoh::Result<Publisher<'static>> {
    let qos = with_express_override(
        traffic,
        publisher_qos(traffic, pacing),
        std::env::var(CONTROL_EXPRESS_ENV).ok().as_deref(),
    );
    session
        .declare_publisher(key)
        .priority(qos.priority)
        .congestion_control(qos.congestion_control)
        .express(qos.express)
        .encoding(encoding)
        .wait()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_announced_schema_names_the_wire_format_version() {
        assert_eq!(
            WIRE_SCHEMA,
            format!("rehabexos-wire-v{}", protocol::wire::FORMAT_VERSION)
        );
    }

    #[test]
    fn the_express_override_touches_only_control_traffic() {
        for pacing in [Pacing::RealTime, Pacing::Lockstep] {
            let control = publisher_qos(Traffic::Control, pacing);
            let safety = publisher_qos(Traffic::SafetyCommand, pacing);
            let c = Traffic::Control;
            assert!(!control.express, "control traffic is batched by default");
            assert!(with_express_override(c, control, Some("1")).express);
            assert!(!with_express_override(c, control, Some("0")).express);
            assert!(!with_express_override(c, control, Some("yes")).express);
            assert!(!with_express_override(c, control, None).express);
            assert!(with_express_override(Traffic::SafetyCommand, safety, Some("0")).express);
            assert_eq!(
                with_express_override(c, control, Some("1")).priority,
                Priority::RealTime
            );
        }
    }

    /// In lockstep a stop must not be overtaken by the setpoints sent after it (zenoh
    /// orders messages only within a priority); in real time it stays below the Drop
    /// control queue.
    #[test]
    fn in_lockstep_a_stop_shares_the_control_queue() {
        let lockstep = |t| publisher_qos(t, Pacing::Lockstep);
        assert_eq!(
            lockstep(Traffic::SafetyCommand).priority,
            lockstep(Traffic::Control).priority
        );
        assert_eq!(
            lockstep(Traffic::SafetyCommand).congestion_control,
            CongestionControl::Block
        );
        let real_time = |t| publisher_qos(t, Pacing::RealTime);
        assert_eq!(
            real_time(Traffic::SafetyCommand).priority,
            Priority::InteractiveHigh
        );
        assert_eq!(
            real_time(Traffic::Control).congestion_control,
            CongestionControl::Drop
        );
    }
}
