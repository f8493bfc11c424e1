"""What an episode bag holds, shared by the writer (episode_bag.py) and the reader (reader.py).

A bag holds up to six topics, one message of each per step, all sharing one header stamp:

- the image, in one of two forms (``image_format``), named the way image_transport names its transports:
  - ``"raw"``: ``/camera/image_raw`` as sensor_msgs/msg/Image, encoding ``rgb8``, exact pixels;
  - ``"jpeg"`` (default, ~10x smaller): ``/camera/image_raw/compressed`` as sensor_msgs/msg/CompressedImage,
    JPEG at ``jpeg_quality`` (default 90), format ``"rgb8; jpeg compressed bgr8"``: the string
    compressed_image_transport writes, so its subscribers (and rqt) decode it back to rgb8. The JPEG holds BGR
    pixels, as every JPEG written by OpenCV-based ROS code does;
- the depth (REP 118: planar depth, z along the optical axis, aligned pixel for pixel with the image), in one
  of three forms (``depth_format``):
  - ``"png"`` (default): ``/camera/depth/image_raw/compressedDepth`` as sensor_msgs/msg/CompressedImage in
    compressed_depth_image_transport's layout: format ``"16UC1; compressedDepth png"``, data = its 12-byte
    ConfigHeader (int32 compression format 0 = INV_DEPTH, then two float32 depth quantisation parameters,
    unused for 16UC1 and written as 0) followed by the PNG of the 16-bit image;
  - ``"raw"``: ``/camera/depth/image_raw`` as sensor_msgs/msg/Image, encoding ``16UC1``;
  - ``"none"``: no depth topic.
  Both forms hold millimetres (uint16), 0 = no reading; csr_ros.bag.reader.decode_depth reads them (and
  32FC1 metres) back;
- ``/camera/pose`` (``camera_pose=True``, default): geometry_msgs/msg/PoseStamped, frame_id ``"map"``, the
  pose of the camera optical frame (frame_id ``"camera"``: x right, y down, z forward, REP 103) in the room
  frame (csr_ros.sim.world.optical_pose), quaternion x, y, z, w;
- ``/camera/camera_info``: sensor_msgs/msg/CameraInfo, pinhole from the field of view, plumb_bob with zero
  distortion, R identity, P = [K | 0];
- ``/agent/step``: csr_msgs/msg/AgentStep (episode, phase, step index, action, success, pose, end_of_phase on
  the last step);
- ``/csr/gt/detections``: csr_msgs/msg/DetectionArray of the ground-truth boxes (instance id, pickupable,
  score 1.0, image size).

Camera topics (image, depth, camera_info, detections) use frame_id ``"camera"``. The bag's own receive time
of each message is its header stamp plus 0-5 us in the fixed topic order camera_info, depth, camera pose,
image, detections, agent step (absent topics leave no gap): tools that order by receive time (ros2 bag play,
our reader) then replay one step in a defined order, with the AgentStep that may carry end_of_phase last.

Every topic is recorded with one offered QoS profile, reliable / volatile / keep-last 10 with infinite
deadline, lifespan and lease: a reliable publisher on replay serves both reliable and best-effort
(sensor-data) subscribers, which a best-effort profile would not.

The episode metadata is ``csr_episode.json`` in the bag directory and, compact, metadata.yaml's
``custom_data`` under the key ``csr_episode``.
"""

from __future__ import annotations

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_IMAGE_TOPIC = "/camera/image_raw/compressed"
CAMERA_INFO_TOPIC = "/camera/camera_info"
AGENT_STEP_TOPIC = "/agent/step"
GT_DETECTIONS_TOPIC = "/csr/gt/detections"
DEPTH_TOPIC = "/camera/depth/image_raw"
COMPRESSED_DEPTH_TOPIC = "/camera/depth/image_raw/compressedDepth"
CAMERA_POSE_TOPIC = "/camera/pose"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
AGENT_STEP_TYPE = "csr_msgs/msg/AgentStep"
DETECTION_ARRAY_TYPE = "csr_msgs/msg/DetectionArray"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"

CAMERA_FRAME_ID = "camera"
EPISODE_FILE = "csr_episode.json"
CUSTOM_DATA_KEY = "csr_episode"
# Receive-time offset between the topics of one step (see the module docstring).
TOPIC_ORDER_OFFSET_NS = 1_000
MAX_TOPICS_PER_STEP = 6

# rmw's "infinite" duration as Fast DDS reports it, which is what rosbag2 (Jazzy) records.
_INFINITE = QosTime(9_223_372_036, 854_775_807)
OFFERED_QOS = Qos(
    QosHistory.KEEP_LAST,
    10,
    QosReliability.RELIABLE,
    QosDurability.VOLATILE,
    _INFINITE,
    _INFINITE,
    QosLiveliness.AUTOMATIC,
    _INFINITE,
    False,
)
