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

change_detector:
  ros__parameters:
    # Walkthrough and unshuffle nodes are the same object when their object-feature cosine exceeds this.
    object_match_threshold: 0.4
    # A matched object moved when its scene-node cosine is below this (paper: 0.8). With ground-truth matching
    # the shipped encoder's best is 0.97 (val F1 0.98, csr_eval); with the inferred matching no value works yet.
    moved_threshold: 0.8
