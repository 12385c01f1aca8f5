//! Entry point of the `replay_input` fuzz target (`fuzz/`), also replayed over its corpus by
//! the test suite: what `flexrec replay` and `flexrec play` read from a recording, and what
//! `flexrec record --from-play` reads from the bus announcement.

use crate::inspect::InspectOptions;
use crate::play::{Announcement, PlayOptions};
use crate::run::Replay;

/// The bytes as a recording: `play`'s planning pass, then a replay pass with the inspector on
/// (to a disabled rerun stream: every message decoded, every cloud deprojected and coloured,
/// the layout predicted), the stiffness plugin and an output file. Then the bytes as a play
/// announcement.
pub fn replay_input(data: &[u8]) {
    let file = flexrec_schemas::fuzz::ScratchFile::new(data, "mcap");
    let _ = crate::play::plan(file.path(), &PlayOptions::new());
    let out = file.sibling("mcap");
    if let Ok(stiffness) = crate::builtin_plugin("stiffness") {
        let options = InspectOptions::new().cloud_threads(1);
        let _ = Replay::new(file.path())
            .rerun(rerun::RecordingStream::disabled(), options)
            .plugin(stiffness)
            .out(&out)
            .run(&mut |_| {});
    }
    let _ = Announcement::from_bytes(data);
}
