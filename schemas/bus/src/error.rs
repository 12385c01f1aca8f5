//! The error type of the bus.

/// Everything that can go wrong on the bus. Each variant names the topic, service or domain involved.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A topic name does not follow the ROS 2 topic rules the bus accepts.
    #[error("invalid topic name {topic:?}: {reason}")]
    InvalidTopic {
        /// The rejected topic name.
        topic: String,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// A domain (session prefix) name is not usable.
    #[error("invalid bus domain {domain:?}: {reason}")]
    InvalidDomain {
        /// The rejected domain.
        domain: String,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// A node name (device name) is not usable.
    #[error("invalid node name {name:?}: {reason}")]
    InvalidNodeName {
        /// The rejected node name.
        name: String,
        /// Why it was rejected.
        reason: String,
    },
    /// A topic specification is self-contradictory (for example a zero queue depth).
    #[error("invalid settings for topic {topic}: {reason}")]
    InvalidSpec {
        /// The topic the specification is for.
        topic: String,
        /// What is wrong.
        reason: String,
    },
    /// The transport node of a domain could not be created.
    #[error("cannot create bus node {node:?} in domain {domain:?}: {reason}")]
    CreateNode {
        /// The domain.
        domain: String,
        /// The node name.
        node: String,
        /// The transport's reason.
        reason: String,
    },
    /// A service could not be opened or created (for example another process created it with different QoS).
    #[error("cannot open service {service:?} for topic {topic}: {reason}")]
    OpenService {
        /// The topic.
        topic: String,
        /// The transport-level service name.
        service: String,
        /// The transport's reason.
        reason: String,
    },
    /// A topic's service exists with a setting other than this process asks for: another
    /// process on the domain created it from other stream specifications.
    #[error("{0}")]
    ServiceMismatch(Box<ServiceMismatch>),
    /// A publisher, subscriber, notifier or listener port could not be created.
    #[error("cannot create {port} port for topic {topic}: {reason}")]
    CreatePort {
        /// The topic (or the wake-up service) the port belongs to.
        topic: String,
        /// Which kind of port.
        port: &'static str,
        /// The transport's reason.
        reason: String,
    },
    /// A sample could not be loaned from shared memory.
    #[error("cannot loan a {len}-byte sample on topic {topic}: {reason}")]
    Loan {
        /// The topic.
        topic: String,
        /// The requested payload length in bytes.
        len: usize,
        /// The transport's reason.
        reason: String,
    },
    /// A payload is larger than the header can describe.
    #[error("payload of {len} bytes on topic {topic} exceeds the bus limit of {max} bytes")]
    PayloadTooLarge {
        /// The topic.
        topic: String,
        /// The payload length in bytes.
        len: usize,
        /// The largest payload the bus carries.
        max: usize,
    },
    /// Serialising straight into a loaned sample failed (usually: the sample was too small).
    #[error("writing the payload of topic {topic} into a {max_len}-byte sample failed: {source}")]
    Serialize {
        /// The topic.
        topic: String,
        /// The loaned sample's length in bytes.
        max_len: usize,
        /// The writer's error.
        #[source]
        source: std::io::Error,
    },
    /// A loaned sample could not be sent.
    #[error("cannot send sample {seq} on topic {topic}: {reason}")]
    Send {
        /// The topic.
        topic: String,
        /// The sequence number the sample would have had.
        seq: u64,
        /// The transport's reason.
        reason: String,
    },
    /// A publisher could not wake the receivers of its domain.
    #[error("cannot notify the receivers of topic {topic}: {reason}")]
    Notify {
        /// The topic.
        topic: String,
        /// The transport's reason.
        reason: String,
    },
    /// Receiving from a topic failed.
    #[error("cannot receive on topic {topic}: {reason}")]
    Receive {
        /// The topic.
        topic: String,
        /// The transport's reason.
        reason: String,
    },
    /// Waiting for samples failed.
    #[error("waiting on the bus of domain {domain:?} failed: {reason}")]
    Wait {
        /// The domain.
        domain: String,
        /// The transport's reason.
        reason: String,
    },
    /// Listing the domain's nodes for liveness failed.
    #[error("cannot list the nodes of domain {domain:?}: {reason}")]
    Liveness {
        /// The domain.
        domain: String,
        /// The transport's reason.
        reason: String,
    },
    /// A benchmark run did not complete.
    #[error("bus benchmark with {payload_len}-byte samples failed: {reason}")]
    Bench {
        /// The payload length in bytes.
        payload_len: usize,
        /// What went wrong.
        reason: String,
    },
}

/// The details of [`BusError::ServiceMismatch`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "topic {topic} on bus domain {domain:?} exists with {setting} {existing}, this process needs {requested}: \
     the process that created it uses other stream specifications (another flexrec version, or a \
     receiver with its own settings); stop it, or use a domain of its own (--domain), and start both \
     from the same flexrec build"
)]
pub struct ServiceMismatch {
    /// The topic.
    pub topic: String,
    /// The domain.
    pub domain: String,
    /// Which setting differs.
    pub setting: &'static str,
    /// Its value in the existing service.
    pub existing: String,
    /// The value this process requested.
    pub requested: String,
}
