"""A camera stand-in for a flexrec session: numpy RGB frames as sensor_msgs/Image.

Declare it in the session configuration (the topic's max_bytes holds one frame and its
header, width * height * 3 + 4096):

    [[device]]
    name = "lab-camera"
    external = true
    command = ["python3", "camera.py"]

    [[device.topic]]
    topic = "/lab_camera/image_raw"
    type = "sensor_msgs/msg/Image"
    class = "bounded"
    rate_hz = 30
    max_bytes = 2768896

Frame k is due at the session's start plus k / rate; a frame later than --max-late-s is
skipped and reported as the device's own loss (its sequence number is skipped).
"""

import argparse

import numpy as np

from flexrec_device import Device


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--session", help="join record or bus domain (default: as Device finds it)")
    parser.add_argument("--name", help="the [[device]] name (default: $FLEXREC_DEVICE)")
    parser.add_argument("--topic", help="the declared Image topic (default: the first)")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--frame-id", default="lab_camera_optical_frame")
    parser.add_argument(
        "--max-late-s",
        type=float,
        default=0.25,
        help="a frame later than this is dropped, reported as the device's own loss",
    )
    args = parser.parse_args()

    with Device(args.session, args.name) as device:
        topic = args.topic or next(
            t["topic"] for t in device.entry["topics"] if t["type_name"] == "sensor_msgs/msg/Image"
        )
        rate_hz = next(t["rate_hz"] for t in device.entry["topics"] if t["topic"] == topic)
        image = device.publisher(topic)
        h, w = args.height, args.width
        # A gradient with a bar that moves one column block per frame.
        base = np.zeros((h, w, 3), dtype=np.uint8)
        base[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
        base[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
        # One frame buffer: each frame repaints only the bar's old and new columns.
        frame = base.copy()
        bar = None
        device.start()
        for k, due in device.ticks(rate_hz, late_s=args.max_late_s, publishers=[image]):
            if bar is not None:
                frame[:, bar : bar + 16] = base[:, bar : bar + 16]
            bar = (k * 16) % w
            frame[:, bar : bar + 16, 2] = 255
            msg = image.type(
                header=device.header(device.ltc_ns(due), args.frame_id),
                height=h,
                width=w,
                encoding="rgb8",
                is_bigendian=0,
                step=w * 3,
                data=frame.reshape(-1),
            )
            image.publish(msg, device_time_ns=due)
        print(f"{device.name}: {image.published} frames on {topic}, last sequence {image.seq - 1}")


if __name__ == "__main__":
    main()
