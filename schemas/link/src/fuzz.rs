//! Entry point of the `link_wire` fuzz target (`fuzz/`), also replayed over its corpus by the
//! test suite: what the recording host's downlink does with the bytes of one zenoh sample a
//! peer sent, up to the bus publish.

use crate::wire::{self, LinkCompression, MAX_PAYLOAD_LEN};

/// The payload bounds a fuzz input picks from (its first byte's low three bits): none, a few
/// bytes, a small message, a depth image, the catalogue's largest message (a 1280x800 RGB image
/// and its header), the global cap, and a topic claiming more than the cap.
pub const MAX_LENS: [usize; 8] = [
    0,
    64,
    4096,
    640 * 576 * 2 + 4096,
    1280 * 800 * 3 + 4096,
    MAX_PAYLOAD_LEN,
    usize::MAX,
    1,
];

/// The message types a link topic carries, which the rest of the first byte picks (and a type
/// outside flexrec's message set, forwarded unchecked).
pub const TYPES: [&str; 12] = [
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/CameraInfo",
    "sensor_msgs/msg/PointCloud2",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/WrenchStamped",
    "flexrec_msgs/msg/Contact",
    "flexrec_msgs/msg/Timecode",
    "flexrec_msgs/msg/TriangleMesh",
    "flexrec_msgs/msg/Scalars",
    "tf2_msgs/msg/TFMessage",
    "vendor_msgs/msg/Unknown",
];

/// Payloads up to this length are encoded again in every compression and decoded back (larger
/// ones would make each input slow).
const ROUND_TRIP_MAX: usize = 1 << 20;

/// The first byte of `data` picks the topic (its payload bound, [`MAX_LENS`], and message type,
/// [`TYPES`]); the rest is the sample as it arrived. It goes through the downlink's checks (the
/// wire form, every length bounded, then the payload decoded as its type). A sample accepted
/// must hold no more than its bound, and its header and payload must survive being encoded again
/// in every compression.
pub fn link_wire(data: &[u8]) {
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    let max_len = MAX_LENS[usize::from(pick & 7)];
    let type_name = TYPES[usize::from(pick >> 3) % TYPES.len()];
    let bound = max_len.min(MAX_PAYLOAD_LEN);
    match crate::downlink::check_sample(bytes, max_len, type_name) {
        Ok((header, payload)) => {
            assert!(payload.len() <= bound, "{} > {bound}", payload.len());
            assert_eq!(header.payload_len, payload.len() as u64);
            if payload.len() > ROUND_TRIP_MAX {
                return;
            }
            for c in [
                LinkCompression::None,
                LinkCompression::Lz4,
                LinkCompression::Zstd,
            ] {
                let mut again = Vec::new();
                wire::encode_into(&header, &payload, c, &mut again);
                assert!(again.len() <= wire::max_encoded_len(payload.len()), "{c:?}");
                let (h, p) = crate::downlink::check_sample(&again, max_len, type_name)
                    .unwrap_or_else(|e| panic!("{c:?}: an accepted sample encoded again: {e}"));
                assert_eq!(h, header, "{c:?}");
                assert_eq!(*p, *payload, "{c:?}");
            }
        }
        Err(why) => assert!(!why.is_empty()),
    }
}

/// The seeds of the `link_wire` corpus (`fuzz/corpus/link_wire/seed-*`), by name: real samples
/// as an uplink encodes them (an image, a compressed image, a pose and a timecode, in every
/// compression), and what a hostile peer makes of them (a decompression bomb, lengths that lie,
/// samples cut short), each behind the first byte that picks its topic.
pub fn seeds() -> Vec<(String, Vec<u8>)> {
    use flexrec_bus::SampleHeader;
    use flexrec_schemas::{cdr, flexrec_msgs, geometry_msgs, sensor_msgs, std_msgs};
    let pick = |max: usize, type_name: &str| -> u8 {
        let m = MAX_LENS
            .iter()
            .position(|&l| l == max)
            .expect("a bound of MAX_LENS");
        let t = TYPES
            .iter()
            .position(|&t| t == type_name)
            .expect("a type of TYPES");
        (t as u8) << 3 | m as u8
    };
    let header = |seq: u64| SampleHeader {
        seq,
        device_time_ns: 1_767_261_600_000_000_000 + seq as i64 * 33_333_333,
        log_time_ns: 1_767_261_600_001_000_000 + seq as i64 * 33_333_333,
        payload_len: 0,
        flags: 0,
        source_seq: seq as u32,
        publish_wall_ns: 1_767_261_600_002_000_000 + seq as i64 * 33_333_333,
    };
    let (w, h) = (64u32, 48u32);
    let depth = cdr::encode(&sensor_msgs::Image {
        header: std_msgs::Header::new(1_000, "kinect_0_depth_optical_frame"),
        height: h,
        width: w,
        encoding: "16UC1".into(),
        is_bigendian: 0,
        step: 2 * w,
        data: (0..2 * w * h).map(|i| (i / 7 % 251) as u8).collect(),
    })
    .expect("an image encodes");
    let jpeg = cdr::encode(&sensor_msgs::CompressedImage {
        header: std_msgs::Header::new(2_000, "kinect_0_rgb_optical_frame"),
        format: "jpeg".into(),
        data: [0xFF, 0xD8, 0xFF, 0xE0]
            .into_iter()
            .chain([0; 60])
            .collect(),
    })
    .expect("a compressed image encodes");
    let pose = cdr::encode(&geometry_msgs::PoseStamped {
        header: std_msgs::Header::new(3_000, "base"),
        ..Default::default()
    })
    .expect("a pose encodes");
    let timecode = cdr::encode(&flexrec_msgs::Timecode {
        header: std_msgs::Header::new(4_000, "ltc"),
        hours: 10,
        minutes: 0,
        seconds: 1,
        frames: 2,
        rate: 30.0,
        ..Default::default()
    })
    .expect("a timecode encodes");
    let image_max = MAX_LENS[3];
    let small = MAX_LENS[2];
    let messages: [(&str, &str, usize, &[u8]); 4] = [
        ("depth", "sensor_msgs/msg/Image", image_max, &depth),
        ("jpeg", "sensor_msgs/msg/CompressedImage", small, &jpeg),
        ("pose", "geometry_msgs/msg/PoseStamped", small, &pose),
        ("timecode", "flexrec_msgs/msg/Timecode", small, &timecode),
    ];
    let mut out = Vec::new();
    let mut push = |name: String, pick: u8, bytes: &[u8]| {
        let mut data = vec![pick];
        data.extend_from_slice(bytes);
        out.push((name, data));
    };
    for (i, (name, type_name, max, payload)) in messages.into_iter().enumerate() {
        for c in [
            LinkCompression::None,
            LinkCompression::Lz4,
            LinkCompression::Zstd,
        ] {
            let mut bytes = Vec::new();
            wire::encode_into(&header(i as u64), payload, c, &mut bytes);
            let c = format!("{c:?}").to_lowercase();
            push(format!("{name}-{c}"), pick(max, type_name), &bytes);
            if name != "depth" {
                continue;
            }
            // Cut short: in the header, in the length, in the payload.
            for cut in [wire::HEADER_LEN - 1, wire::HEADER_LEN + 2, bytes.len() - 5] {
                push(
                    format!("{name}-{c}-cut{cut}"),
                    pick(max, type_name),
                    &bytes[..cut],
                );
            }
            if c != "none" {
                // The length in front of the payload lies: less, more, and 4 GiB.
                for (lie, claimed) in [
                    ("less", payload.len() as u32 - 1),
                    ("more", payload.len() as u32 + 1),
                    ("4gib", u32::MAX),
                ] {
                    let mut lying = bytes.clone();
                    lying[wire::HEADER_LEN..wire::HEADER_LEN + 4]
                        .copy_from_slice(&claimed.to_le_bytes());
                    push(format!("{name}-{c}-{lie}"), pick(max, type_name), &lying);
                }
            }
        }
    }
    // Bombs: a megabyte of zeros, claimed honestly, for a topic of a few kilobytes and for the
    // global cap.
    let zeros = vec![0u8; 1 << 20];
    for c in [LinkCompression::Lz4, LinkCompression::Zstd] {
        let mut bytes = Vec::new();
        wire::encode_into(&header(9), &zeros, c, &mut bytes);
        let c = format!("{c:?}").to_lowercase();
        push(
            format!("bomb-{c}"),
            pick(small, "sensor_msgs/msg/Image"),
            &bytes,
        );
        push(
            format!("bomb-{c}-cap"),
            pick(MAX_PAYLOAD_LEN, "sensor_msgs/msg/Image"),
            &bytes,
        );
    }
    // An image whose own data length claims 2 GiB: the wire form is right, the CDR lies.
    let mut image = depth.clone();
    let at = image.len() - (2 * w * h) as usize - 4;
    image[at..at + 4].copy_from_slice(&(1u32 << 31).to_le_bytes());
    push(
        "depth-cdr-length-lies".into(),
        pick(image_max, "sensor_msgs/msg/Image"),
        &wire::encode(&header(10), &image),
    );
    out
}
