"""Echo node for the interface round-trip test: every project type in, the same type out."""

import sys

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

import cvdsfm_ros.msg as msgs

TYPES = [n for n in dir(msgs) if n[0].isupper() and not n.startswith('Metaclass')]
QOS = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)


def main() -> int:
    """Republish /rt_in/<Type> on /rt_out/<Type> after a full deserialize/serialize cycle."""
    rclpy.init()
    node = rclpy.create_node('cvdsfm_echo')
    pubs = {}
    for name in TYPES:
        cls = getattr(msgs, name)
        pubs[name] = node.create_publisher(cls, f'/rt_out/{name}', QOS)
        node.create_subscription(cls, f'/rt_in/{name}', lambda m, n=name: pubs[n].publish(m),
                                 QOS)
    print('ready', flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
