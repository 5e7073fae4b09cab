"""Topic and service names of the suite (SPEC 5), relative or node-private, so a whole
suite moves with ``__ns`` and remaps; at the root namespace they resolve to the names in
the comments. A client calls another node's service by the relative ``<node>/<service>``,
which resolves in the caller's own namespace. The topics a bag holds are the bag layout's
(`pbd_msgs_py.convert`), made relative."""

from __future__ import annotations

from pbd_msgs_py import convert

JOINT_STATES = convert.JOINT_STATES_TOPIC.lstrip("/")
"""/joint_states: sensor_msgs/JointState of the arm."""
COMMAND = "wam/command"
"""/wam/command: trajectory_msgs/JointTrajectory for the simulated arm (the default of the
``command_topic`` parameter; a ros2_control arm takes
``<controller>/joint_trajectory``)."""
STATUS = "wam/status"
"""/wam/status: std_msgs/String JSON progress of the simulated arm's motions."""
ROBOT_DESCRIPTION = "robot_description"
"""/robot_description: std_msgs/String URDF (latched), as robot_state_publisher offers it."""
PLAN_PATH = convert.PLAN_PATH_TOPIC.lstrip("/")
"""/plan/path: nav_msgs/Path of the latest plan's tool poses."""
PLAN_TRAJECTORY = convert.PLAN_TRAJECTORY_TOPIC.lstrip("/")
"""/plan/joint_trajectory: trajectory_msgs/JointTrajectory of the latest plan."""
NEIGHBOR_GRAPH = "pbd/neighbor_graph"
"""/pbd/neighbor_graph: visualization_msgs/MarkerArray of the model."""
QUESTION = "pbd/question"
"""/pbd/question: std_msgs/String JSON of the question being shown."""
TASK_FRAME = convert.TASK_FRAME_TOPIC.lstrip("/")
"""/pbd/task_frame: geometry_msgs/PoseStamped of the rig (``base_T_task``)."""
MODEL_UPDATED = "pbd/model_updated"
"""/pbd/model_updated: std_msgs/String JSON announcing a new model or answer."""
SCRIPTED_ANSWER = "~/scripted_answer"
"""/sim_wam/scripted_answer: the simulated teacher's answer to the question shown."""

RECORDER_START = "recorder/start"
RECORDER_STOP = "recorder/stop"
LEARN = "learner/learn"
PLAN = "planner/plan"
ASK = "teacher_query/ask"
ANSWERS = {"prefer_a": "a", "prefer_b": "b", "no_preference": "none", "no_difference": "same"}
"""teacher_query's answer services (``teacher_query/<name>``) and the answer each records."""
