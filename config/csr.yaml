# csr_ros parameters, in ROS 2 --params-file format: one section per node.
# The plain-Python commands (benchmarks, evaluation) read the same sections through csr_ros.config.

detector:
  ros__parameters:
    # Where boxes come from: "learned" (the shipped class-agnostic detector), "gt" (the bag's ground-truth
    # boxes, the paper's GT-box ablation) or "proposals" (classical OpenCV proposals).
    backend: "learned"
    # learned backend: minimum objectness score of a box.
    score_threshold: 0.3
    # Boxes smaller than this many pixels are dropped (paper: 0.4 % of the image, 200 px at 224 x 224).
    min_area: 200.0
    # At most this many boxes per frame, best score first (0 = all). The encoder sees n^2 pairs per frame.
    max_detections: 20
    # 3D grounding: lift each box with the depth image, the camera pose and the CameraInfo of its frame
    # (false: 2D boxes, the paper's appearance-only CSR). Without a depth stream the detector says so once
    # and publishes 2D boxes.
    use_depth: true
    compressed_depth: true
    depth_topic: "camera/depth/image_raw/compressedDepth"
    camera_pose_topic: "camera/pose"
    camera_info_topic: "camera/camera_info"
    # How long an image waits for its depth and pose (they share its header stamp).
    depth_wait_s: 0.5
    # A box's position is the robust centroid of the middle half (per side) of the box; readings outside
    # [min_depth_m, max_depth_m] are holes.
    depth_central_fraction: 0.5
    min_depth_m: 0.1
    max_depth_m: 10.0
    # Cells a side of the coarse depth image each frame keeps for visibility checks.
    view_grid: 32

graph_builder:
  ros__parameters:
    # M_CSR: a local node matches a global node when their cosine is strictly above this. The paper uses 0.5;
    # calibrate_thresholds chose 0.65 on 18 val episodes for the shipped eight-stage encoder (tracking ARI
    # 0.441; 0.427 at 0.6, 0.429 at 0.7, 0.393 at 0.5) and 0.6 for the six-stage encoder before it (0.376).
    # Earlier encoders, whose features were more concentrated, needed 0.7-0.85: recalibrate with every new
    # encoder, on enough episodes (6 chose 0.5 once, which did not hold up).
    match_threshold: 0.65
    # How matched features are merged: "ema" = normalise((old + new) / 2), the official CSR code;
    # "mean" = normalise(sum of all observations), the count-weighted mean; "first" = never updated (the
    # No-Update baseline of the tracking evaluation).
    averaging: "ema"
    # Embodied state graph: poses within these tolerances are one state.
    position_tolerance_m: 0.1
    rotation_tolerance_deg: 10.0
    # 3D-gated M_CSR for nodes with positions: a pair farther apart than max(gate_m, gate_extent_factor *
    # the smaller extent) never matches; within the gate a pair matches when cosine - distance_weight *
    # distance exceeds geometric_match_threshold. Calibrated on val episodes (README, 3D grounding).
    use_geometry: true
    geometric_match_threshold: 0.2
    distance_weight: 0.0
    gate_m: 0.1
    gate_extent_factor: 1.0

change_detector:
  ros__parameters:
    # Walkthrough and unshuffle nodes are the same object when their object-feature cosine exceeds this.
    object_match_threshold: 0.4
    # A matched object moved when its scene-node cosine is below this (paper: 0.8). With ground-truth matching
    # the shipped encoder's best is 0.97 (val F1 0.98, csr_eval); with the inferred matching no value works yet.
    moved_threshold: 0.8
    # The geometric rule, used when both graphs have node positions (README, 3D grounding); false: the
    # scene-feature rule above only.
    use_geometry: true
    # In-place matching across the phases: within max(gate_m, gate_extent_factor * the smaller extent), the
    # assignment maximises cosine - distance_weight * distance; a pair matches above in_place_threshold.
    distance_weight: 0.5
    gate_m: 0.5
    gate_extent_factor: 0.5
    in_place_threshold: 0.9
    # ... and its scene cosine must exceed this: shuffles often swap look-alikes between places, and the
    # scene features tell those apart (one object in both phases: 0.8 +- 0.1; two objects: 0.3 +- 0.2).
    in_place_scene_threshold: 0.55
    # A matched object moved when it is farther than moved_distance_m + moved_extent_factor * extent.
    moved_distance_m: 0.3
    moved_extent_factor: 0.25
    # Gone / appeared: the place was seen by at least min_place_views views of the other phase (the depth there
    # not nearer than the place minus visibility_tolerance_m + visibility_extent_factor * extent), no look-alike
    # above occupied_threshold stands there, the object is not furniture (extent <= max_movable_extent_m)
    # and was seen min_observations times; the gone and the appeared pair into moves above pair_threshold.
    min_place_views: 1
    visibility_tolerance_m: 0.1
    visibility_extent_factor: 0.5
    occupied_threshold: 0.95
    max_movable_extent_m: 1.2
    min_observations: 1
    pair_threshold: 0.9

planner:
  ros__parameters:
    # Pick up and place from states within this horizontal distance of the object's 3D position, when the
    # change report gives one (the simulator's interaction distance).
    reach_m: 1.5
