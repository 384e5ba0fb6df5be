"""Start the cvdsfm_ros node graph: ros2 launch cvdsfm_ros cvdsfm.launch.py [config:=FILE]."""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODES = ('tile_server', 'cross_view_prior', 'feature_matcher', 'mapper')


def generate_launch_description() -> LaunchDescription:
    """Describe the graph: four nodes sharing one parameter file and the Fast DDS profile."""
    share = get_package_share_directory('cvdsfm_ros')
    config = LaunchConfiguration('config')
    actions = [
        DeclareLaunchArgument('config', default_value=os.path.join(share, 'config',
                                                                   'cvdsfm.yaml'),
                              description='ROS 2 parameter file of the graph'),
    ]
    if not os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE'):
        actions.append(SetEnvironmentVariable('FASTRTPS_DEFAULT_PROFILES_FILE',
                                              os.path.join(share, 'config', 'fastdds.xml')))
    for name in NODES:
        actions.append(Node(package='cvdsfm_ros', executable=name, name=name,
                            parameters=[config], output='screen', emulate_tty=True))
    return LaunchDescription(actions)
