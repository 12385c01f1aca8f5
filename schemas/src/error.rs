//! The error type of `flexrec-schemas`.

use std::path::PathBuf;

/// Everything that can go wrong encoding, decoding, writing or reading flexrec data.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A CDR payload is shorter than its 4-byte encapsulation header.
    #[error("CDR payload of {len} bytes is shorter than the 4-byte encapsulation header")]
    CdrTooShort {
        /// Payload length in bytes.
        len: usize,
    },
    /// The encapsulation header names a representation flexrec does not read.
    #[error("unsupported CDR encapsulation {kind:#06x} (expected 0x0001 CDR_LE or 0x0000 CDR_BE)")]
    CdrEncapsulation {
        /// The representation identifier found.
        kind: u16,
    },
    /// Encoding a message failed.
    #[error("encoding {type_name} as CDR failed: {source}")]
    CdrEncode {
        /// ROS type name.
        type_name: &'static str,
        /// The codec's error.
        source: cdr_encoding::Error,
    },
    /// Decoding a message failed.
    #[error("decoding {type_name} from {len} CDR bytes failed: {source}")]
    CdrDecode {
        /// ROS type name.
        type_name: &'static str,
        /// Payload length in bytes.
        len: usize,
        /// The codec's error.
        source: cdr_encoding::Error,
    },
    /// A message type is not part of the flexrec message set.
    #[error("unknown message type `{0}` (not in schemas/msg)")]
    UnknownType(String),
    /// A message definition line could not be parsed.
    #[error("message definition {type_name}, line {line}: {reason}")]
    Definition {
        /// Type whose definition is broken.
        type_name: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// An I/O error on a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The MCAP library reported an error while writing.
    #[error("writing MCAP {path}: {source}")]
    McapWrite {
        /// The file (or `<memory>`).
        path: PathBuf,
        /// The library's error.
        source: mcap::McapError,
    },
    /// A topic was written that was never registered, or registered twice with different types.
    #[error("topic {topic}: {reason}")]
    Topic {
        /// Topic name.
        topic: String,
        /// What is wrong.
        reason: String,
    },
    /// The file is not an MCAP file, or is damaged.
    #[error(
        "{path}: {reason} at byte {offset} (after {messages} good messages{last}); the data before it is readable: `flexrec recover {path_display} -o FIXED.mcap` copies it into a valid file"
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Display form of `path` for the hint.
        path_display: String,
        /// What the reader found.
        reason: String,
        /// Byte offset in the file where reading stopped.
        offset: u64,
        /// Messages read successfully before it.
        messages: u64,
        /// ", last log time ..." or empty.
        last: String,
    },
    /// A message in a file could not be decoded as its channel's type.
    #[error("{path}: topic {topic}, message at log time {log_time_ns} ns: {source}")]
    Message {
        /// The file.
        path: PathBuf,
        /// Topic of the message.
        topic: String,
        /// Its log time.
        log_time_ns: u64,
        /// The decoding error.
        source: Box<Error>,
    },
    /// A topic pattern is not a valid regular expression.
    #[error("invalid {option} regular expression `{pattern}`: {reason}")]
    Regex {
        /// The option or field that carried it (`topics`, `exclude`).
        option: &'static str,
        /// The pattern as given.
        pattern: String,
        /// The regex compiler's message.
        reason: String,
    },
    /// An option's value is not one flexrec accepts.
    #[error("{option} {value:?}: {reason}")]
    OptionValue {
        /// The option (`--live-rate`).
        option: &'static str,
        /// The value as given.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A time window selects nothing of a file, or is empty.
    #[error("{path}: {reason}")]
    Window {
        /// The file.
        path: PathBuf,
        /// What is wrong with the window.
        reason: String,
    },
    /// A file's summary section (its indexes) is missing or cannot be read.
    #[error("{path}: {reason}")]
    Summary {
        /// The file.
        path: PathBuf,
        /// What is missing or wrong.
        reason: String,
    },
    /// The inputs of a merge disagree (same topic and sequence with other content, same-name
    /// attachments or metadata with other content, one topic with two schemas).
    #[error("merge: {count} conflict(s) between the inputs, first: {first}")]
    MergeConflict {
        /// Conflicts found.
        count: u64,
        /// The first one, described.
        first: String,
    },
    /// A tool was asked to write over one of its inputs.
    #[error("refusing to overwrite the input {path}: choose another output file")]
    OutputIsInput {
        /// The input file.
        path: PathBuf,
    },
    /// A channel's schema or encoding is not what the reader expects.
    #[error("topic {topic}: expected {expected}, found {found}")]
    ChannelType {
        /// Topic name.
        topic: String,
        /// Expected schema/encoding.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// JPEG encoding for a sample image failed.
    #[error("JPEG encoding failed: {0}")]
    Jpeg(String),
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
