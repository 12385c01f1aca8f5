//! The live view against a WebSocket client over TCP: what it advertises, what a late
//! subscriber gets at once, what it forwards from the tap, the client bound.

use flexrec_live::{LiveOptions, LiveServer, StaticData, parse_addr};
use flexrec_schemas::RosMessage;
use flexrec_schemas::geometry_msgs::{Vector3, Wrench, WrenchStamped};
use flexrec_schemas::live::{TapOptions, TapTopic, live_tap};
use flexrec_schemas::mcap_io::Attachment;
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::topics::StreamClass;
use futures_util::{SinkExt, StreamExt};
use std::io::Read;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(addr: std::net::SocketAddr) -> Ws {
    let mut request = format!("ws://{addr}").into_client_request().unwrap();
    request
        .headers_mut()
        .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
    tokio::time::timeout(
        Duration::from_secs(30),
        tokio_tungstenite::connect_async(request),
    )
    .await
    .expect("the handshake within 30 s")
    .expect("the server accepts foxglove.sdk.v1")
    .0
}

async fn next(ws: &mut Ws, deadline: Instant) -> Message {
    let left = deadline.saturating_duration_since(Instant::now());
    tokio::time::timeout(left, ws.next())
        .await
        .expect("a message before the deadline")
        .expect("the connection stays open")
        .expect("a valid frame")
}

fn wrench(i: i64) -> Vec<u8> {
    flexrec_schemas::cdr::encode(&WrenchStamped {
        header: Header::new(1_000 + i, "ee"),
        wrench: Wrench {
            force: Vector3 {
                x: 1.0,
                y: 2.0,
                z: i as f64,
            },
            torque: Vector3 {
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
        },
    })
    .unwrap()
}

#[test]
fn a_client_gets_the_schemas_the_latched_data_at_once_and_what_the_tap_forwards() {
    let topics = vec![TapTopic::new(
        "/robot/wrench",
        WrenchStamped::TYPE_NAME,
        StreamClass::Robot,
        false,
    )];
    let mut options = TapOptions::default();
    options.rates.set("robot=all").unwrap();
    let (mut tap, feed) = live_tap(topics, options);
    let tf = flexrec_schemas::cdr::encode(&TFMessage { transforms: vec![] }).unwrap();
    let calibration = br#"{"cameras": {}, "object": {"rest_pose": {"translation": [0, 0, 0.05], "rotation_xyzw": [0, 0, 0, 1]}}}"#;
    let statics = StaticData {
        tf_static: Some((77, tf.clone())),
        attachments: vec![
            Attachment {
                name: "calibration.json".into(),
                media_type: "application/json".into(),
                log_time_ns: 5,
                create_time_ns: 5,
                data: calibration.to_vec(),
            },
            Attachment {
                name: "template_sponge.obj".into(),
                media_type: "model/obj".into(),
                log_time_ns: 5,
                create_time_ns: 5,
                data: b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".to_vec(),
            },
        ],
    };
    let server = LiveServer::start(
        LiveOptions::new()
            .addr(parse_addr("127.0.0.1:0").unwrap())
            .max_clients(1),
        feed,
        statics,
    )
    .expect("the live view starts");
    let addr = server.local_addr();

    // Nobody watches yet: not copied.
    tap.offer(0, 1, 1, 1, &wrench(1));

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut ws = rt.block_on(connect(addr));
    let mut channels = std::collections::BTreeMap::new();
    while channels.len() < 4 {
        if let Message::Text(t) = rt.block_on(next(&mut ws, deadline)) {
            let op: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
            eprintln!("server: {}", op["op"]);
            if op["op"] == "advertise" {
                for c in op["channels"].as_array().unwrap() {
                    eprintln!("  advertised {}", c["topic"]);
                    channels.insert(c["topic"].as_str().unwrap().to_string(), c.clone());
                }
            }
        }
    }
    let w = &channels["/robot/wrench"];
    assert_eq!(w["encoding"], "cdr");
    assert_eq!(w["schemaEncoding"], "ros2msg");
    assert_eq!(w["schemaName"], WrenchStamped::TYPE_NAME);
    assert_eq!(w["schema"].as_str().unwrap(), WrenchStamped::schema_text());
    assert_eq!(channels["/tf_static"]["schemaName"], TFMessage::TYPE_NAME);
    assert_eq!(
        channels["/flexrec/template_mesh"]["schemaName"],
        "foxglove.SceneUpdate"
    );
    assert_eq!(channels["/flexrec/calibration"]["encoding"], "json");

    // Over the bound: refused at once, with a reason.
    let mut second = std::net::TcpStream::connect(addr).unwrap();
    second
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut answer = String::new();
    let _ = second.read_to_string(&mut answer);
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer:?}");

    let subscribe = serde_json::json!({"op": "subscribe", "subscriptions": [
        {"id": 1, "channelId": w["id"]},
        {"id": 2, "channelId": channels["/tf_static"]["id"]},
        {"id": 3, "channelId": channels["/flexrec/calibration"]["id"]},
    ]});
    rt.block_on(ws.send(Message::Text(subscribe.to_string().into())))
        .unwrap();
    let mut latched = std::collections::BTreeMap::new();
    let mut wrench_seen = None;
    let mut i = 2;
    while latched.len() < 2 || wrench_seen.is_none() {
        // The subscription reaches the tap asynchronously: offer until one comes through.
        tap.offer(0, i as u32, i as u64, i as u64, &wrench(i));
        i += 1;
        let left = deadline.saturating_duration_since(Instant::now());
        assert!(
            !left.is_zero(),
            "latched {latched:?}, wrench {wrench_seen:?}"
        );
        let msg =
            rt.block_on(async { tokio::time::timeout(Duration::from_millis(50), ws.next()).await });
        let Ok(Some(Ok(Message::Binary(b)))) = msg else {
            continue;
        };
        assert_eq!(b[0], 1, "message data");
        let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
        let log_time = u64::from_le_bytes(b[5..13].try_into().unwrap());
        let payload = b[13..].to_vec();
        match sub {
            1 => wrench_seen = Some((log_time, payload)),
            _ => {
                latched.insert(sub, (log_time, payload));
            }
        }
    }
    assert_eq!(latched[&2], (77, tf), "/tf_static as written");
    assert_eq!(
        latched[&3].1,
        calibration.to_vec(),
        "the calibration as attached"
    );
    let (log_time, payload) = wrench_seen.unwrap();
    assert_eq!(
        payload,
        wrench(log_time as i64),
        "the tap's payload, byte for byte"
    );

    let report = tap.report();
    let c = report.topics[0].1;
    assert!(c.unwatched >= 1 && c.forwarded >= 1, "{c:?}");
    assert_eq!(c.offered, c.forwarded + c.skipped());
    assert_eq!(report.notes["clients_refused"], "1");
    drop(tap);
    let summary = server.stop();
    assert_eq!((summary.clients_served, summary.clients_refused), (1, 1));
    assert!(summary.samples_sent >= 1);
}
