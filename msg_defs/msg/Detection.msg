# One class-agnostic 2D detection (an object box) in an image.
# Pixel coordinates in the image frame of the detection's image: origin at the top-left corner of the
# top-left pixel, x to the right, y down; x_max/y_max are exclusive edges, so a full 224x224 frame is
# [0, 0, 224, 224].

float32 x_min        # left edge, pixels
float32 y_min        # top edge, pixels
float32 x_max        # right edge, pixels (> x_min)
float32 y_max        # bottom edge, pixels (> y_min)
float32 score        # detector confidence in [0, 1]; 1.0 for ground-truth boxes

int32 INSTANCE_UNKNOWN = -1     # instance_id value when no ground truth exists
int32 instance_id    # ground-truth object instance id from the simulator, or INSTANCE_UNKNOWN (-1)
bool pickupable      # ground truth: the object can be picked up (false when unknown)

# 3D grounding, from the depth inside the box and the camera pose (see DetectionArray.view):
geometry_msgs/Point position   # metres, in view.frame_id: the robust 3D centroid of the box's central region
float32 extent                 # metres: the diagonal of the box at its depth (0 when not valid)
bool position_valid            # false: no usable depth in the box (no depth image, holes, out of range)
