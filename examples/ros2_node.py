"""ROS 2 node that drives a robot with an exported GTRL policy (numpy only + rclpy).

    python examples/ros2_node.py --policy policy.npz --goals 3.0 -2.0 \
        --image-topic /camera/image_raw --odom-topic /odom
    python examples/ros2_node.py --policy policy.npz --goals 2 0  4 2  2 4  0 2   # a loop

Subscribes to a camera (sensor_msgs/Image, rgb8 or bgr8) and odometry (nav_msgs/Odometry) with
sensor-data QoS, and publishes geometry_msgs/Twist on /cmd_vel through `RobotLoop` at the
policy's training rate (its metadata's control period: 5 Hz for dt = 0.2 s; another --rate is
refused unless --override-rate), stopping at each goal in turn. Zero velocity whenever a
reading is bad (no message yet, a malformed image, a non-finite pose, a stamp that is not
finite, more than --future-tolerance seconds ahead of the node's clock, older than
--stale-after seconds or older than the previous message) or anything fails: the node logs
when it stops and why (RobotLoop's fault reason) and when it drives again, and prints the
fault counts at exit.
rclpy is imported here only, so the rest of the runtime needs no ROS.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from gtrl_jax.runtime.inference import load
from gtrl_jax.runtime.robot import RobotLoop


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="policy.npz written by `gtrl export`")
    ap.add_argument("--goals", type=float, nargs="+", required=True, metavar="X Y",
                    help="goal points in the odometry frame, metres (x1 y1 x2 y2 ...), in order")
    ap.add_argument("--image-topic", default="/camera/image_raw")
    ap.add_argument("--odom-topic", default="/odom")
    ap.add_argument("--cmd-topic", default="/cmd_vel")
    ap.add_argument("--rate", type=float, default=None,
                    help="decisions per second (default: the policy's training rate)")
    ap.add_argument("--override-rate", action="store_true",
                    help="run at --rate even though the policy was trained at another rate")
    ap.add_argument("--pause", type=float, default=1.0, help="seconds of zero velocity at a goal")
    ap.add_argument("--stale-after", type=float, default=0.5, help="seconds before an input is stale")
    ap.add_argument("--future-tolerance", type=float, default=0.05,
                    help="seconds a message stamp may be ahead of this node's clock (clock "
                         "skew between machines) before it is refused")
    args = ap.parse_args(argv)
    if len(args.goals) % 2:
        ap.error("--goals takes x y pairs")
    goals = [tuple(args.goals[i:i + 2]) for i in range(0, len(args.goals), 2)]

    import rclpy  # only here: the runtime itself never needs ROS
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    policy = load(args.policy)
    rclpy.init()
    node = Node("gtrl_policy")
    latest = {"frame": None, "pose": None}

    def now() -> float:
        return node.get_clock().now().nanoseconds * 1e-9

    def stamp(msg) -> float:
        return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9

    def on_image(msg: Image) -> None:
        if msg.encoding not in ("rgb8", "bgr8"):
            node.get_logger().error(f"unsupported image encoding {msg.encoding}",
                                    throttle_duration_sec=5.0)
            return
        if msg.step < msg.width * 3 or len(msg.data) < msg.height * msg.step:
            # a truncated message: keep the last good frame, which goes stale and stops the robot
            node.get_logger().error(f"malformed image ({msg.width}x{msg.height}, step {msg.step}, "
                                    f"{len(msg.data)} bytes)", throttle_duration_sec=5.0)
            return
        img = np.frombuffer(msg.data, np.uint8)[: msg.height * msg.step]
        img = img.reshape(msg.height, msg.step)[:, : msg.width * 3]
        img = img.reshape(msg.height, msg.width, 3)
        latest["frame"] = (img[..., ::-1] if msg.encoding == "bgr8" else img, stamp(msg))

    def on_odom(msg: Odometry) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        latest["pose"] = ((p.x, p.y, yaw), stamp(msg))

    node.create_subscription(Image, args.image_topic, on_image, qos_profile_sensor_data)
    node.create_subscription(Odometry, args.odom_topic, on_odom, qos_profile_sensor_data)
    pub = node.create_publisher(Twist, args.cmd_topic, 10)

    def get(name):
        if latest[name] is None:
            raise TimeoutError(f"no {name} received yet")
        return latest[name]

    def send(v: float, omega: float) -> None:
        msg = Twist()
        msg.linear.x, msg.angular.z = float(v), float(omega)
        pub.publish(msg)

    # Every fault is a zero-velocity tick; on_error sees each one (throttled here), tick() logs
    # the changes between driving and stopped.
    loop = RobotLoop(policy, lambda: get("frame"), lambda: get("pose"), send, goals=goals,
                     rate_hz=args.rate, override_rate=args.override_rate, pause_s=args.pause,
                     stale_after_s=args.stale_after, future_tolerance_s=args.future_tolerance,
                     clock=now,
                     on_error=lambda e: node.get_logger().warn(f"{loop.status}: {e}",
                                                               throttle_duration_sec=1.0))
    legs_logged, stopped_for = [0], [None]
    running = ("driving", "paused", "goal_reached", "done")

    def tick() -> None:
        loop.tick()
        if loop.status not in running and stopped_for[0] != loop.status:
            node.get_logger().warn(f"stopped (zero velocity): {loop.status}")
            stopped_for[0] = loop.status
        elif loop.status in running and stopped_for[0] is not None:
            node.get_logger().info(f"inputs good again after {stopped_for[0]}: {loop.status}")
            stopped_for[0] = None
        for leg in loop.legs[legs_logged[0]:]:
            node.get_logger().info(f"reached goal {leg['goal']}: {leg['distance_m']:.2f} m in "
                                   f"{leg['time_s']:.1f} s")
        legs_logged[0] = len(loop.legs)

    node.create_timer(loop.period, tick)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        send(0.0, 0.0)
        summary = loop.summary()
        print(f"gtrl_policy: {summary['ticks']} ticks, {len(summary['legs'])} of {len(goals)} "
              f"goals reached, zero-velocity ticks by reason: {summary['faults'] or 'none'}")
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
