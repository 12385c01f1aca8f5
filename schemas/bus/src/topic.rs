//! Domains (session prefixes), topic names and per-topic quality of service.

use crate::error::BusError;

/// Longest domain name accepted by [`BusDomain::new`].
pub const MAX_DOMAIN_LEN: usize = 64;

/// Longest topic name accepted by [`TopicSpec::new`] (the transport's service names are limited to 255 bytes).
pub const MAX_TOPIC_LEN: usize = 200;

/// A bus domain: every node, service and shared-memory file of one recording session carries the domain as a
/// prefix, so two sessions on one host never see each other's topics or nodes.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct BusDomain {
    name: String,
}

impl BusDomain {
    /// A domain named `name`: 1 to [`MAX_DOMAIN_LEN`] ASCII letters, digits, `_` or `-`.
    pub fn new(name: &str) -> Result<Self, BusError> {
        let err = |reason| BusError::InvalidDomain {
            domain: name.to_owned(),
            reason,
        };
        if name.is_empty() {
            return Err(err("empty"));
        }
        if name.len() > MAX_DOMAIN_LEN {
            return Err(err("longer than 64 bytes"));
        }
        if !name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return Err(err("only ASCII letters, digits, '_' and '-' are allowed"));
        }
        Ok(Self {
            name: name.to_owned(),
        })
    }

    /// The domain name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The prefix of every shared-memory and node file of this domain.
    pub fn file_prefix(&self) -> String {
        format!("flexrec_{}_", self.name)
    }
}

/// Delivery policy of one topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QosClass {
    /// Never drop: the receiver queue holds `depth` samples and a publisher whose receiver queue is full waits
    /// until the receiver has taken one. For small, low-rate streams that must be complete (robot state,
    /// timecode, force). A receiver attaches to a new publisher on its first drain after the publisher
    /// appeared (the publisher wakes it on creation); samples beyond `depth` sent before that are lost and
    /// counted as gaps, so a device should create its publisher before it starts streaming.
    Reliable {
        /// Samples the receiver queue holds before the publisher waits.
        depth: usize,
    },
    /// Never block the publisher: the receiver queue holds the newest `depth` samples and the oldest is
    /// overwritten when it is full. Every overwritten sample shows up as a sequence gap and is counted. For
    /// cameras, whose sensor loop must never stall.
    BestEffort {
        /// Samples the receiver queue holds before the oldest is overwritten.
        depth: usize,
    },
}

impl QosClass {
    /// Best effort (overwrite the oldest) when `overwrite_oldest`, else reliable; `depth` samples.
    pub fn new(overwrite_oldest: bool, depth: usize) -> Self {
        if overwrite_oldest {
            QosClass::BestEffort { depth }
        } else {
            QosClass::Reliable { depth }
        }
    }

    /// The receiver queue depth in samples.
    pub fn depth(&self) -> usize {
        match *self {
            QosClass::Reliable { depth } | QosClass::BestEffort { depth } => depth,
        }
    }

    /// Whether the oldest queued sample is overwritten when the queue is full.
    pub fn overwrites_oldest(&self) -> bool {
        matches!(self, QosClass::BestEffort { .. })
    }
}

/// One topic: its ROS 2 name, its delivery policy and its shared-memory sizing. Publisher and receiver of a
/// topic must use equal specifications; the transport refuses to connect them otherwise.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSpec {
    name: String,
    qos: QosClass,
    initial_max_len: usize,
    max_publishers: usize,
    max_subscribers: usize,
    block_timeout: std::time::Duration,
    history: usize,
}

impl TopicSpec {
    /// A topic named `name` (a ROS 2 topic such as `/kinect_0/color/image_raw/compressed`: starts with `/`,
    /// segments of ASCII letters, digits and `_` that do not start with a digit, no empty segment, no trailing
    /// `/`) with the given policy.
    pub fn new(name: &str, qos: QosClass) -> Result<Self, BusError> {
        validate_topic(name)?;
        if qos.depth() == 0 {
            return Err(BusError::InvalidSpec {
                topic: name.to_owned(),
                reason: "queue depth must be at least 1".to_owned(),
            });
        }
        Ok(Self {
            name: name.to_owned(),
            qos,
            initial_max_len: 4096,
            max_publishers: 2,
            max_subscribers: 2,
            block_timeout: std::time::Duration::from_secs(1),
            history: 0,
        })
    }

    /// A latched topic (ROS 2 durability transient local, history depth `history`): each
    /// publisher keeps its newest `history` samples and hands them to every receiver that
    /// subscribes later, while the publisher lives; a receiver that was there already gets each
    /// sample once, as it is sent. For state published once or rarely (static transforms). At
    /// most the queue depth (a receiver's queue must hold the history); 0 is volatile, the
    /// default.
    pub fn latched(mut self, history: usize) -> Result<Self, BusError> {
        if history > self.qos.depth() {
            return Err(BusError::InvalidSpec {
                topic: self.name,
                reason: format!(
                    "a history of {history} samples does not fit the receiver queue of {}",
                    self.qos.depth()
                ),
            });
        }
        self.history = history;
        Ok(self)
    }

    /// Samples a publisher keeps for receivers that subscribe later: 0 unless
    /// [latched](TopicSpec::latched).
    pub fn history(&self) -> usize {
        self.history
    }

    /// Payload bytes a publisher reserves per sample up front; larger samples grow the reservation (to the
    /// next power of two) on first use. Default: 4096.
    pub fn initial_max_len(mut self, bytes: usize) -> Self {
        self.initial_max_len = bytes.max(1);
        self
    }

    /// Publishers the topic admits at once (a restarted device needs a second slot until its dead
    /// predecessor is cleaned up). Default: 2.
    pub fn max_publishers(mut self, n: usize) -> Self {
        self.max_publishers = n.max(1);
        self
    }

    /// Receivers the topic admits at once (each costs `depth` samples of shared memory per publisher).
    /// Default: 2.
    pub fn max_subscribers(mut self, n: usize) -> Self {
        self.max_subscribers = n.max(1);
        self
    }

    /// How long a [`QosClass::Reliable`] publisher waits for a receiver whose queue stays full before it gives
    /// that receiver up for this one sample (counted in `PublisherStats::delivery_timeouts`); later samples
    /// are then given up for it at once, without waiting, until one gets through again. A receiver that
    /// keeps up never gets near it; it keeps a device from hanging on a wedged or dead recorder. It is also
    /// how long a new reliable publisher waits for the connected receivers to attach. Only the publisher
    /// uses it. Default: 1 s.
    pub fn block_timeout(mut self, timeout: std::time::Duration) -> Self {
        self.block_timeout = timeout;
        self
    }

    /// How long a reliable publisher waits for a full receiver queue.
    pub fn reliable_block_timeout(&self) -> std::time::Duration {
        self.block_timeout
    }

    /// The ROS 2 topic name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The delivery policy.
    pub fn qos(&self) -> QosClass {
        self.qos
    }

    /// Payload bytes reserved per sample up front.
    pub fn initial_len(&self) -> usize {
        self.initial_max_len
    }

    /// Publishers admitted at once.
    pub fn publisher_limit(&self) -> usize {
        self.max_publishers
    }

    /// Receivers admitted at once.
    pub fn subscriber_limit(&self) -> usize {
        self.max_subscribers
    }

    /// The transport-level service name of this topic (`flexrec` followed by the topic, e.g.
    /// `flexrec/kinect_0/color/image_raw/compressed`). The domain separates sessions, so it is not repeated
    /// here.
    pub fn service_name(&self) -> String {
        format!("{SERVICE_PREFIX}{}", self.name)
    }
}

/// What every topic's service name starts with, followed by the topic.
pub const SERVICE_PREFIX: &str = "flexrec";

fn validate_topic(name: &str) -> Result<(), BusError> {
    let err = |reason| BusError::InvalidTopic {
        topic: name.to_owned(),
        reason,
    };
    if name.len() > MAX_TOPIC_LEN {
        return Err(err("longer than 200 bytes"));
    }
    let Some(rest) = name.strip_prefix('/') else {
        return Err(err("must start with '/'"));
    };
    if rest.is_empty() {
        return Err(err("has no segment after '/'"));
    }
    for segment in rest.split('/') {
        if segment.is_empty() {
            return Err(err("has an empty segment ('//' or a trailing '/')"));
        }
        if segment.as_bytes()[0].is_ascii_digit() {
            return Err(err("a segment starts with a digit"));
        }
        if !segment
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_')
        {
            return Err(err("only ASCII letters, digits, '_' and '/' are allowed"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros_topics_map_to_service_names() {
        let spec = TopicSpec::new(
            "/kinect_0/color/image_raw/compressed",
            QosClass::BestEffort { depth: 4 },
        )
        .unwrap();
        assert_eq!(
            spec.service_name(),
            "flexrec/kinect_0/color/image_raw/compressed"
        );
    }

    #[test]
    fn bad_topics_are_rejected_with_reason() {
        for (bad, why) in [
            ("kinect", "start with '/'"),
            ("/", "no segment"),
            ("/a//b", "empty segment"),
            ("/a/", "empty segment"),
            ("/0cam", "digit"),
            ("/cam-0", "only ASCII"),
        ] {
            let e = TopicSpec::new(bad, QosClass::Reliable { depth: 1 }).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains(why) && msg.contains(bad), "{bad}: {msg}");
        }
        let e = TopicSpec::new("/a", QosClass::BestEffort { depth: 0 }).unwrap_err();
        assert!(e.to_string().contains("depth"), "{e}");
        let e = TopicSpec::new("/tf_static", QosClass::Reliable { depth: 2 })
            .unwrap()
            .latched(3)
            .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("/tf_static") && msg.contains("history of 3") && msg.contains("of 2"),
            "{msg}"
        );
    }

    #[test]
    fn domains_are_validated() {
        assert_eq!(
            BusDomain::new("s_42-a").unwrap().file_prefix(),
            "flexrec_s_42-a_"
        );
        assert!(BusDomain::new("").is_err());
        assert!(BusDomain::new("a/b").is_err());
        assert!(BusDomain::new(&"x".repeat(65)).is_err());
    }
}
