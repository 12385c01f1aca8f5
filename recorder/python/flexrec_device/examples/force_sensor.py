"""A 1 kHz force-torque sensor for a flexrec session: geometry_msgs/WrenchStamped.

Declare it in the session configuration:

    [[device]]
    name = "ft-sensor"
    external = true
    command = ["python3", "force_sensor.py"]

    [[device.topic]]
    topic = "/ft_sensor/wrench"
    type = "geometry_msgs/msg/WrenchStamped"
    class = "never-drop"
    rate_hz = 1000

Sample k is due at the session's start plus k / rate; a sample later than --max-late-s is
skipped and reported as the device's own loss.
"""

import argparse
import math

from flexrec_device import Device


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--session", help="join record or bus domain (default: as Device finds it)")
    parser.add_argument("--name", help="the [[device]] name (default: $FLEXREC_DEVICE)")
    parser.add_argument("--topic", help="the declared WrenchStamped topic (default: the first)")
    parser.add_argument("--frame-id", default="ft_sensor_link")
    parser.add_argument(
        "--max-late-s",
        type=float,
        default=1.0,
        help="a sample later than this (a stalled machine) is the device's own loss",
    )
    args = parser.parse_args()

    with Device(args.session, args.name) as device:
        topic = args.topic or next(
            t["topic"]
            for t in device.entry["topics"]
            if t["type_name"] == "geometry_msgs/msg/WrenchStamped"
        )
        rate_hz = next(t["rate_hz"] for t in device.entry["topics"] if t["topic"] == topic)
        wrench = device.publisher(topic)
        types = device.typestore.types
        Wrench, Vector3 = types["geometry_msgs/msg/Wrench"], types["geometry_msgs/msg/Vector3"]
        device.start()
        for k, due in device.ticks(rate_hz, late_s=args.max_late_s, publishers=[wrench]):
            t = k / rate_hz
            msg = wrench.type(
                header=device.header(device.ltc_ns(due), args.frame_id),
                wrench=Wrench(
                    force=Vector3(x=0.5 * math.sin(2 * math.pi * t), y=0.0, z=-9.81 + 0.1 * t),
                    torque=Vector3(x=0.0, y=0.01 * math.cos(2 * math.pi * t), z=0.0),
                ),
            )
            wrench.publish(msg, device_time_ns=due)
            if wrench.published % 1000 == 0:
                print(f"{device.name}: {wrench.published} samples", flush=True)
        print(f"{device.name}: {wrench.published} samples on {topic}, last sequence {wrench.seq - 1}")


if __name__ == "__main__":
    main()
