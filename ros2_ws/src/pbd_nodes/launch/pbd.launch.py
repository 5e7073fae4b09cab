"""The pbd suite: ``ros2 launch pbd_nodes pbd.launch.py bag_dir:=/path/to/bags``.

sim_wam, recorder, learner, planner and teacher_query share ``bag_dir`` (models go to
``<bag_dir>/model``); bag_player is started on its own (``ros2 run pbd_nodes bag_player``).
``robot:=ur5`` (or ``panda``) simulates and learns that arm; ``robot:=urdf base_link:=L
tip_link:=L`` takes the URDF from the latched ``/robot_description`` topic (as
robot_state_publisher provides it) for the learner, and sim_wam simulates it from its own
``robot_description`` parameter. The planner and teacher_query take the robot from the
model.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    bag_dir = LaunchConfiguration("bag_dir")
    scenario = LaunchConfiguration("scenario")
    common = {"bag_dir": bag_dir}
    arm = {name: LaunchConfiguration(name) for name in ("robot", "base_link", "tip_link")}
    return LaunchDescription([
        DeclareLaunchArgument("bag_dir", default_value="bags",
                              description="directory of the demo_NNN bags"),
        DeclareLaunchArgument("scenario", default_value="artist",
                              description="scenario of the simulated teacher"),
        DeclareLaunchArgument("robot", default_value="wam",
                              description="the arm: wam, panda, ur5 or urdf"),
        DeclareLaunchArgument("base_link", default_value="",
                              description="first link of the arm's chain (robot:=urdf)"),
        DeclareLaunchArgument("tip_link", default_value="",
                              description="last link of the arm's chain (robot:=urdf)"),
        Node(package="pbd_nodes", executable="sim_wam", name="sim_wam",
             parameters=[{"scenario": scenario, **arm}]),
        Node(package="pbd_nodes", executable="recorder", name="recorder",
             parameters=[common]),
        Node(package="pbd_nodes", executable="learner", name="learner",
             parameters=[{**common, **arm}]),
        Node(package="pbd_nodes", executable="planner", name="planner",
             parameters=[common]),
        Node(package="pbd_nodes", executable="teacher_query", name="teacher_query",
             parameters=[common]),
    ])
