//! The joint's I/O as the control loop sees it: receive the next sensor sample (with a
//! timeout), send a motor command. [`JointIo`] is the seam between the loop and the
//! hardware: [`ZenohJointIo`] gets the samples from sim-plant over Zenoh; a drive
//! implementation can be added beside it without touching the loop.
//!
//! This is the only module of the library that does I/O.

use std::time::Duration;

use protocol::{
    Encoder, JointId, Keys, MotorCommand, Pacing, SensorSample, Traffic, WireError, publisher_qos,
};
use thiserror::Error;
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;

/// Samples the sensor queue holds before the transport waits for the agent (only reached
/// if the loop has stalled; in real time the loop skips to the newest sample anyway).
pub const SENSOR_QUEUE_DEPTH: usize = 64;

/// A failure of the joint's I/O. The loop counts these; none is fatal by itself.
#[derive(Debug, Error)]
pub enum IoError {
    /// Bytes arrived that are not a valid sensor sample.
    #[error("sensor sample rejected: {0}")]
    Decode(#[from] WireError),
    /// The transport is gone (session closed).
    #[error("sensor channel closed: {0}")]
    Closed(String),
    /// A command could not be sent.
    #[error("motor command not sent: {0}")]
    Send(String),
}

impl IoError {
    /// Whether the rejected sample had a NaN or infinite field (a sensor fault, not only a
    /// transport one).
    pub fn is_not_finite_sample(&self) -> bool {
        matches!(self, IoError::Decode(WireError::NonFinite { .. }))
    }
}

/// One joint's sensor input and motor output.
pub trait JointIo {
    /// The next sensor sample, waiting at most `timeout`; `Ok(None)` on timeout.
    fn recv_sensor(&mut self, timeout: Duration) -> Result<Option<SensorSample>, IoError>;
    /// Sends a motor command without waiting on the network beyond the transport's queue.
    fn send_command(&mut self, command: &MotorCommand) -> Result<(), IoError>;
}

/// The simulated joint: samples from `<prefix>/<joint>/sensor`, commands to
/// `<prefix>/<joint>/command` with the control QoS of the pacing.
pub struct ZenohJointIo {
    /// None when the samples go to a receive callback instead ([`Self::without_queue`]).
    subscriber: Option<Subscriber<FifoChannelHandler<Sample>>>,
    publisher: Publisher<'static>,
    encoder: Encoder,
    /// In real time only the newest queued sample is worth a control step.
    skip_to_newest: bool,
    skipped: u64,
}

impl std::fmt::Debug for ZenohJointIo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohJointIo")
            .field("skip_to_newest", &self.skip_to_newest)
            .field("skipped", &self.skipped)
            .finish_non_exhaustive()
    }
}

impl ZenohJointIo {
    pub fn new(
        session: &zenoh::Session,
        keys: &Keys,
        joint: JointId,
        pacing: Pacing,
    ) -> zenoh::Result<Self> {
        let subscriber = session
            .declare_subscriber(keys.sensor(joint))
            .with(zenoh::handlers::FifoChannel::new(SENSOR_QUEUE_DEPTH))
            .wait()?;
        let mut io = Self::without_queue(session, keys, joint, pacing)?;
        io.subscriber = Some(subscriber);
        Ok(io)
    }

    /// The command side only: the joint's samples are handed to a callback declared with
    /// [`Self::declare_sensor_callback`], and [`JointIo::recv_sensor`] reports the
    /// channel closed.
    pub fn without_queue(
        session: &zenoh::Session,
        keys: &Keys,
        joint: JointId,
        pacing: Pacing,
    ) -> zenoh::Result<Self> {
        let publisher = protocol::qos::declare_publisher(
            session,
            keys.command(joint),
            publisher_qos(Traffic::Control, pacing),
            protocol::qos::wire_encoding(),
        )?;
        Ok(Self {
            subscriber: None,
            publisher,
            encoder: Encoder::new(),
            skip_to_newest: pacing == Pacing::RealTime,
            skipped: 0,
        })
    }

    /// Subscribes `on_sample` to the joint's sensor key: it runs on zenoh's receive
    /// thread for every sample, in arrival order, so it must not block.
    pub fn declare_sensor_callback(
        session: &zenoh::Session,
        keys: &Keys,
        joint: JointId,
        on_sample: impl Fn(Sample) + Send + Sync + 'static,
    ) -> zenoh::Result<Subscriber<()>> {
        session
            .declare_subscriber(keys.sensor(joint))
            .callback(on_sample)
            .wait()
    }

    /// Samples skipped because a newer one was already queued (real time only).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// A received sample's bytes as a sensor sample.
    pub fn decode(sample: &Sample) -> Result<SensorSample, IoError> {
        let bytes = sample.payload().to_bytes();
        Ok(protocol::decode::<SensorSample>(&bytes)?)
    }
}

impl JointIo for ZenohJointIo {
    fn recv_sensor(&mut self, timeout: Duration) -> Result<Option<SensorSample>, IoError> {
        let Some(subscriber) = &self.subscriber else {
            return Err(IoError::Closed(String::from(
                "the samples go to the receive callback, not to a queue",
            )));
        };
        let first = subscriber
            .recv_timeout(timeout)
            .map_err(|e| IoError::Closed(e.to_string()))?;
        let Some(first) = first else {
            return Ok(None);
        };
        let mut newest = Self::decode(&first);
        if self.skip_to_newest {
            while let Ok(Some(next)) = subscriber.try_recv() {
                // A bad sample behind a good one is still reported: it is a sensor event.
                newest = Self::decode(&next);
                self.skipped += 1;
            }
        }
        newest.map(Some)
    }

    fn send_command(&mut self, command: &MotorCommand) -> Result<(), IoError> {
        let bytes = self.encoder.encode(command)?;
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|e| IoError::Send(e.to_string()))
    }
}
