//! [`ZenohJointIo`]: the joint's I/O ([`JointIo`]) over Zenoh, for sim-plant's samples
//! and commands.

use std::time::Duration;

use joint_agent::io::{IoError, JointIo};
use protocol::{Encoder, JointId, Keys, MotorCommand, Pacing, SensorSample};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;
use zenoh_driver::qos::SENSOR_QUEUE_DEPTH;
use zenoh_driver::{Traffic, publisher_qos};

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
        let publisher = zenoh_driver::qos::declare_publisher(
            session,
            keys.command(joint),
            publisher_qos(Traffic::Control, pacing),
            zenoh_driver::qos::wire_encoding(),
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
