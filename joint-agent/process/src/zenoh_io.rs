//! The agent node's Zenoh I/O: [`ZenohOutbox`] publishes what the node sends on the
//! publishers its declarations name (QoS by traffic and pacing), and [`SensorQueue`]
//! receives the joint's sensor samples for a control thread that waits on them.

use std::time::{Duration, Instant};

use joint_agent::node::COMMAND;
use protocol::node::{Declarations, Outbox, PayloadEncoding, PublicationId, QueryId};
use protocol::{JointId, Keys, Pacing, SensorSample, WireError};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;
use zenoh_driver::publisher_qos;
use zenoh_driver::qos::{SENSOR_QUEUE_DEPTH, declare_publisher, json_encoding, wire_encoding};

/// The node's publishers, by [`PublicationId`]. A failed put is counted, never fatal.
pub struct ZenohOutbox {
    publishers: Vec<Publisher<'static>>,
    put_errors: Vec<u64>,
    /// When the first motor command put of the current step returned (the answer time).
    command_put_at: Option<Instant>,
}

impl ZenohOutbox {
    /// Declares a publisher for each of `declarations`' publications.
    pub fn declare(
        session: &zenoh::Session,
        declarations: &Declarations,
        pacing: Pacing,
    ) -> zenoh::Result<Self> {
        let publishers = declarations
            .publications
            .iter()
            .map(|p| {
                let encoding = match p.encoding {
                    PayloadEncoding::Wire => wire_encoding(),
                    PayloadEncoding::Json => json_encoding(),
                };
                declare_publisher(
                    session,
                    p.key.clone(),
                    publisher_qos(p.traffic, pacing),
                    encoding,
                )
            })
            .collect::<zenoh::Result<Vec<_>>>()?;
        Ok(Self {
            put_errors: vec![0; publishers.len()],
            publishers,
            command_put_at: None,
        })
    }

    /// Puts on `publication` that failed.
    pub fn put_errors(&self, publication: PublicationId) -> u64 {
        self.put_errors.get(publication.0).copied().unwrap_or(0)
    }

    /// Forgets the last command put's time (before a step whose answer time counts).
    pub fn start_answer(&mut self) {
        self.command_put_at = None;
    }

    /// When the first command put since [`Self::start_answer`] returned.
    pub fn command_put_at(&self) -> Option<Instant> {
        self.command_put_at
    }
}

impl Outbox for ZenohOutbox {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        let failed = self
            .publishers
            .get(publication.0)
            .is_none_or(|publisher| publisher.put(payload).wait().is_err());
        if failed && let Some(count) = self.put_errors.get_mut(publication.0) {
            *count += 1;
        }
        if publication == COMMAND && self.command_put_at.is_none() {
            self.command_put_at = Some(Instant::now());
        }
    }

    /// The process answers its queries on their own threads and callbacks.
    fn reply(&mut self, _query: QueryId, _payload: &[u8]) {}
}

/// The joint's sensor samples, queued for the control thread (`--step-on
/// control-thread`).
pub struct SensorQueue {
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
    /// In real time only the newest queued sample is worth a control step.
    skip_to_newest: bool,
    skipped: u64,
}

impl SensorQueue {
    pub fn declare(
        session: &zenoh::Session,
        keys: &Keys,
        joint: JointId,
        pacing: Pacing,
    ) -> zenoh::Result<Self> {
        let subscriber = session
            .declare_subscriber(keys.sensor(joint))
            .with(zenoh::handlers::FifoChannel::new(SENSOR_QUEUE_DEPTH))
            .wait()?;
        Ok(Self {
            subscriber,
            skip_to_newest: pacing == Pacing::RealTime,
            skipped: 0,
        })
    }

    /// Samples skipped because a newer one was already queued (real time only).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The next sample (the newest queued, in real time), decoded, waiting at most
    /// `timeout`; `Ok(None)` on timeout, `Err` when the subscription is gone.
    pub fn recv(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<Result<SensorSample, WireError>>, String> {
        let Some(first) = self
            .subscriber
            .recv_timeout(timeout)
            .map_err(|e| e.to_string())?
        else {
            return Ok(None);
        };
        let mut newest = decode(&first);
        if self.skip_to_newest {
            while let Ok(Some(next)) = self.subscriber.try_recv() {
                // A bad sample behind a good one is still reported: it is a sensor event.
                newest = decode(&next);
                self.skipped += 1;
            }
        }
        Ok(Some(newest))
    }
}

/// A received sample's bytes as a sensor sample.
pub fn decode(sample: &Sample) -> Result<SensorSample, WireError> {
    protocol::decode::<SensorSample>(&sample.payload().to_bytes())
}

/// Subscribes `on_sample` to the joint's sensor key: it runs on zenoh's receive thread
/// for every sample, in arrival order, so it must not block.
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
