//! Entry points of the fuzz targets over the recorder's inputs (`fuzz/`), also replayed over
//! their corpora by the test suite: the session configuration and the bus samples the writer
//! turns into messages.

use crate::config::SessionConfig;
use crate::document::SessionDocument;
use crate::writer::{LatencyHistogram, MessageFields};

/// The wall time a fuzzed configuration is resolved at (the plan's default LTC start): fixed, so
/// a crash reproduces.
const NOW_NS: i64 = 1_767_261_600_000_000_000;

/// `flexrec session --config FILE` on a file holding `data`: a TOML configuration or a session
/// document, parsed, checked and resolved as a session would. A document that resolves must
/// give back the same session: its own document read again resolves to the same hash.
pub fn session_config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let config = if text.trim_start().starts_with('{') {
        match SessionDocument::from_json(text.as_bytes(), "fuzz") {
            Ok(doc) => SessionConfig::from_document(&doc),
            Err(_) => return,
        }
    } else {
        match SessionConfig::parse(text) {
            Ok(c) => c,
            Err(_) => return,
        }
    };
    let Ok((doc, _worlds)) = SessionDocument::resolve(
        &config.plan(),
        &config.devices.enabled(),
        config.chunk_policy(),
        NOW_NS,
    ) else {
        return;
    };
    let _ = doc.planned_bytes();
    let again = SessionDocument::from_json(&doc.to_json(), "fuzz (again)")
        .expect("a resolved document reads back");
    let again = SessionConfig::from_document(&again);
    let (redone, _) = SessionDocument::resolve(
        &again.plan(),
        &again.devices.enabled(),
        again.chunk_policy(),
        NOW_NS,
    )
    .expect("a document's own session resolves");
    assert_eq!(
        doc.config_hash(),
        redone.config_hash(),
        "a session document does not record the same session again"
    );
}

/// Bus samples as the writer receives them (see [`flexrec_bus::fuzz::samples`]): each accepted
/// sample's header becomes message fields and latencies.
pub fn bus_sample(data: &[u8]) {
    // One histogram for every input (it has 100 001 buckets: not worth zeroing per input).
    static LATENCY: std::sync::Mutex<Option<LatencyHistogram>> = std::sync::Mutex::new(None);
    let mut guard = LATENCY.lock().unwrap_or_else(|e| e.into_inner());
    let latency = guard.get_or_insert_with(LatencyHistogram::default);
    let stats = flexrec_bus::fuzz::samples(data, |header, _payload| {
        let m = MessageFields::of(header);
        latency.add(m.latency_ns(NOW_NS));
        latency.add(m.latency_ns(i64::MIN));
    });
    let _ = stats.dropped();
    let _ = latency.quantile_s(0.99);
}

/// The link's handshake, both ends: the first byte picks the device kind (and whether the rest
/// is read as the launch its host fetches, the plan fetch, or as the status report and the
/// liveliness key the recording host reads). See `remote`'s `read_launch`.
pub fn link_handshake(data: &[u8]) {
    use crate::streams::DeviceKind;
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    let host = DeviceKind::ALL[usize::from(pick >> 1) % DeviceKind::ALL.len()];
    if pick & 1 == 0 {
        crate::remote::fuzz::launch(bytes, host);
    } else {
        crate::remote::fuzz::status(bytes, host);
    }
}

/// The seeds of the `link_handshake` corpus (`fuzz/corpus/link_handshake/seed-*`), by name.
pub fn link_handshake_seeds() -> Vec<(String, Vec<u8>)> {
    crate::remote::fuzz::seeds()
}

/// Whether the launch of device `host` in `bytes` is accepted by its host (`Err`: why not), as
/// `flexrec host` reads the reply to its plan fetch.
pub fn read_launch(bytes: &[u8], host: crate::streams::DeviceKind) -> crate::Result<bool> {
    crate::remote::fuzz::accepted(bytes, host)
}
