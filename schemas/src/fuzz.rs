//! Entry points of the fuzz targets (`fuzz/`, `cargo fuzz`) over this crate's input paths, and
//! of the corpus replay the test suite runs: both call the same functions, so the corpora the
//! fuzzer grew are checked on every `cargo test` without a nightly toolchain.
//!
//! Each function takes arbitrary bytes and must return without panicking; an `Err` of the code
//! under test is the expected outcome for most inputs. A function that checks an invariant on
//! top (a recovered file is `doctor`-clean) panics when it does not hold, so the fuzzer reports it.

use crate::mcap_io::{McapReader, WriterOptions};
use crate::{cdr, doctor, msgs, summary, tools};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A scratch file holding bytes under test, removed on drop. The readers under test take paths,
/// as the command line gives them.
#[derive(Debug)]
pub struct ScratchFile {
    path: PathBuf,
}

impl ScratchFile {
    /// A new, unique file (per process and call) named `*.<ext>` in the temporary directory.
    pub fn new(data: &[u8], ext: &str) -> Self {
        let path = Self::unique(ext);
        std::fs::write(&path, data)
            .unwrap_or_else(|e| panic!("fuzz harness: cannot write {}: {e}", path.display()));
        Self { path }
    }

    fn unique(ext: &str) -> PathBuf {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir().join(format!("flexrec-fuzz-{}-{n}.{ext}", std::process::id()))
    }

    /// A second scratch path (an output), removed when `self` is dropped.
    pub fn sibling(&self, ext: &str) -> PathBuf {
        let mut p = self.path.clone().into_os_string();
        p.push(".out.");
        p.push(ext);
        PathBuf::from(p)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for ScratchFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        for ext in ["mcap", "json", "rrd"] {
            let _ = std::fs::remove_file(self.sibling(ext));
        }
    }
}

/// The corpus of fuzz target `target` (`fuzz/corpus/<target>/`, in the repository this crate
/// was built from).
pub fn corpus_dir(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/corpus")
        .join(target)
}

/// Checks that every seed the code makes for `target` (`seeds`: name and bytes) is committed in
/// its corpus as `seed-<name>`, byte for byte, so the corpus follows the format it fuzzes;
/// with `FLEXREC_WRITE_FUZZ_SEEDS` set it writes them there first. Panics naming the file that
/// is missing or stale.
pub fn check_seeds(target: &str, seeds: &[(String, Vec<u8>)]) {
    let dir = corpus_dir(target);
    let write = std::env::var_os("FLEXREC_WRITE_FUZZ_SEEDS").is_some();
    for (name, data) in seeds {
        let path = dir.join(format!("seed-{name}"));
        if write {
            std::fs::create_dir_all(&dir)
                .unwrap_or_else(|e| panic!("creating {}: {e}", dir.display()));
            std::fs::write(&path, data)
                .unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
        }
        let committed = std::fs::read(&path).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (FLEXREC_WRITE_FUZZ_SEEDS=1 writes it)",
                path.display()
            )
        });
        assert!(
            &committed == data,
            "{} is not what the code makes (FLEXREC_WRITE_FUZZ_SEEDS=1 rewrites it)",
            path.display()
        );
    }
}

/// Runs `entry` on every file of `target`'s corpus, as the fuzzer would; panics naming every
/// input that panicked (and when the corpus is missing or empty). Returns the inputs run.
pub fn replay_corpus(target: &str, entry: fn(&[u8])) -> usize {
    let dir = corpus_dir(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("the corpus of {target}, {}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "the corpus {} is empty", dir.display());
    let mut failed = Vec::new();
    for file in &files {
        let data =
            std::fs::read(file).unwrap_or_else(|e| panic!("reading {}: {e}", file.display()));
        if std::panic::catch_unwind(|| entry(&data)).is_err() {
            failed.push(file.display().to_string());
        }
    }
    assert!(
        failed.is_empty(),
        "{} of {} inputs of {target} panicked: {failed:#?}",
        failed.len(),
        files.len()
    );
    files.len()
}

/// `flexrec info` and the toolbelt: the summary pass, the overview (`filter`'s window check),
/// `cat` of every message through its Rust type, `filter` and `merge` (of the file with itself:
/// every message a duplicate).
pub fn mcap_summary(data: &[u8]) {
    let file = ScratchFile::new(data, "mcap");
    if let Ok(reader) = McapReader::open(file.path()) {
        let _ = summary::FileSummary::read(&reader, |_| {});
    }
    let _ = tools::overview(file.path());
    let _ = tools::cat::cat(file.path(), &tools::cat::CatOptions::new(), &mut |_| true);
    let out = file.sibling("mcap");
    let _ = tools::filter::filter(
        file.path(),
        &out,
        &tools::filter::FilterOptions::new(),
        &mut |_| {},
    );
    let _ = std::fs::remove_file(&out);
    let inputs = [file.path().to_path_buf(), file.path().to_path_buf()];
    let _ = tools::merge::merge(
        &inputs,
        &out,
        &tools::merge::MergeOptions::new().force(true),
        &mut |_| {},
    );
}

/// Whether a `doctor` problem is about the content, which `recover` copies as it finds it
/// (per-topic order of sequence numbers and log times, payloads that do not decode, the schema
/// text of a type flexrec does not know), rather than about the file's structure.
pub fn is_content_problem(what: &str) -> bool {
    // A foreign type's schema text is copied as it is, damage included.
    let schema_text = what.starts_with("schema ")
        && (what.contains("): ") || what.ends_with("is not UTF-8 text"));
    schema_text
        || what.contains(": sequence goes back from")
        || what.contains("repeated (a duplicate message)")
        || what.contains(": log time goes back by")
        || what.contains(") does not decode: ")
}

/// `flexrec recover`, then `flexrec doctor` on what it wrote: a recovered file must have no
/// structural problem (its messages are the input's, in the input's order: content problems of
/// the input, [`is_content_problem`], stay).
pub fn mcap_recover(data: &[u8]) {
    let file = ScratchFile::new(data, "mcap");
    let out = file.sibling("mcap");
    if crate::mcap_io::recover(file.path(), &out, WriterOptions::new()).is_ok() {
        let report = doctor::doctor(&out).expect("a recovered file is readable");
        let structural: Vec<_> = report
            .problems
            .iter()
            .filter(|p| !is_content_problem(&p.what))
            .collect();
        assert!(
            structural.is_empty(),
            "a recovered file is not doctor-clean: {structural:?}"
        );
    }
}

/// `flexrec doctor`.
pub fn mcap_doctor(data: &[u8]) {
    let file = ScratchFile::new(data, "mcap");
    let _ = doctor::doctor(file.path());
}

/// Decodes `payload` as `M`; when it decodes, its encoding must decode to the same encoding
/// (compared as bytes: NaN fields are not equal to themselves).
fn round_trip<M: crate::RosMessage>(payload: &[u8]) -> bool {
    let Ok(msg) = cdr::decode::<M>(payload) else {
        return false;
    };
    let once = cdr::encode(&msg).expect("a decoded message encodes");
    let again: M = cdr::decode(&once).expect("an encoded message decodes");
    assert_eq!(
        once,
        cdr::encode(&again).expect("encodes"),
        "{} does not survive a round trip",
        M::TYPE_NAME
    );
    true
}

/// A message type by name, with its [`round_trip`].
pub type CdrType = (&'static str, fn(&[u8]) -> bool);

/// The message types [`cdr`] picks from by the first input byte, with their round trip.
pub const CDR_TYPES: [CdrType; 26] = {
    use crate::msgs::*;
    [
        (
            "builtin_interfaces/msg/Time",
            round_trip::<builtin_interfaces::Time>,
        ),
        (
            "flexrec_msgs/msg/Contact",
            round_trip::<flexrec_msgs::Contact>,
        ),
        (
            "flexrec_msgs/msg/Scalars",
            round_trip::<flexrec_msgs::Scalars>,
        ),
        (
            "flexrec_msgs/msg/StreamCounters",
            round_trip::<flexrec_msgs::StreamCounters>,
        ),
        (
            "flexrec_msgs/msg/LinkCounters",
            round_trip::<flexrec_msgs::LinkCounters>,
        ),
        (
            "flexrec_msgs/msg/StreamStatus",
            round_trip::<flexrec_msgs::StreamStatus>,
        ),
        (
            "flexrec_msgs/msg/Timecode",
            round_trip::<flexrec_msgs::Timecode>,
        ),
        (
            "flexrec_msgs/msg/TriangleMesh",
            round_trip::<flexrec_msgs::TriangleMesh>,
        ),
        (
            "geometry_msgs/msg/Point",
            round_trip::<geometry_msgs::Point>,
        ),
        (
            "geometry_msgs/msg/PointStamped",
            round_trip::<geometry_msgs::PointStamped>,
        ),
        ("geometry_msgs/msg/Pose", round_trip::<geometry_msgs::Pose>),
        (
            "geometry_msgs/msg/PoseStamped",
            round_trip::<geometry_msgs::PoseStamped>,
        ),
        (
            "geometry_msgs/msg/Quaternion",
            round_trip::<geometry_msgs::Quaternion>,
        ),
        (
            "geometry_msgs/msg/Transform",
            round_trip::<geometry_msgs::Transform>,
        ),
        (
            "geometry_msgs/msg/TransformStamped",
            round_trip::<geometry_msgs::TransformStamped>,
        ),
        (
            "geometry_msgs/msg/Vector3",
            round_trip::<geometry_msgs::Vector3>,
        ),
        (
            "geometry_msgs/msg/Wrench",
            round_trip::<geometry_msgs::Wrench>,
        ),
        (
            "geometry_msgs/msg/WrenchStamped",
            round_trip::<geometry_msgs::WrenchStamped>,
        ),
        (
            "sensor_msgs/msg/CameraInfo",
            round_trip::<sensor_msgs::CameraInfo>,
        ),
        (
            "sensor_msgs/msg/CompressedImage",
            round_trip::<sensor_msgs::CompressedImage>,
        ),
        ("sensor_msgs/msg/Image", round_trip::<sensor_msgs::Image>),
        (
            "sensor_msgs/msg/PointCloud2",
            round_trip::<sensor_msgs::PointCloud2>,
        ),
        (
            "sensor_msgs/msg/PointField",
            round_trip::<sensor_msgs::PointField>,
        ),
        (
            "sensor_msgs/msg/RegionOfInterest",
            round_trip::<sensor_msgs::RegionOfInterest>,
        ),
        ("std_msgs/msg/Header", round_trip::<std_msgs::Header>),
        ("tf2_msgs/msg/TFMessage", round_trip::<tf2_msgs::TFMessage>),
    ]
};

/// CDR decoding of every message type: the first byte picks the type ([`CDR_TYPES`]), the rest
/// is the payload (encapsulation header included). It is decoded as each reader does (the typed
/// round trip, `doctor`'s check, `cat`'s display), and they must agree on whether it decodes.
pub fn cdr(data: &[u8]) {
    let Some((&pick, payload)) = data.split_first() else {
        return;
    };
    let (type_name, round_trip) = CDR_TYPES[usize::from(pick) % CDR_TYPES.len()];
    let decodes = round_trip(payload);
    let checked = msgs::check_cdr(type_name, payload).expect("every listed type is known");
    let channel = crate::mcap_io::ChannelInfo {
        id: 1,
        topic: "/fuzz".into(),
        message_encoding: "cdr".into(),
        schema: Some(std::sync::Arc::new(crate::mcap_io::SchemaInfo {
            id: 1,
            name: type_name.into(),
            encoding: "ros2msg".into(),
            data: Vec::new(),
        })),
        metadata: Default::default(),
    };
    let shown = tools::cat::decode(&channel, payload, 32);
    assert_eq!(
        decodes,
        checked.is_ok(),
        "doctor disagrees on a {type_name} payload"
    );
    assert_eq!(
        decodes,
        matches!(shown, tools::cat::Decoded::Value(_)),
        "cat disagrees on a {type_name} payload"
    );
}
