# All detections of one image.

std_msgs/Header header   # stamp and frame_id copied from the image the boxes were detected in
uint32 image_width       # width of that image, pixels
uint32 image_height      # height of that image, pixels
Detection[] detections   # in detector order (descending score for learned detectors); may be empty
CameraView view          # the camera pose and coarse depth of this frame (view.valid false without depth)
