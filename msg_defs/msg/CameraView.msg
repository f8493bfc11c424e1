# Where the camera was when one frame was taken, and a coarse image of what it saw: the evidence change
# detection uses to decide whether a place was seen (in view, and the depth there not nearer than it).

bool valid                      # false: the frame had no depth or no camera pose; every other field is empty
string frame_id                 # frame of `pose` and of the detections' positions (the room frame, "room")
geometry_msgs/Pose pose         # the camera optical frame (x right, y down, z forward) in frame_id
float64 fx                      # pinhole intrinsics of the full image, pixels (CameraInfo K)
float64 fy
float64 cx
float64 cy
uint32 width                    # size of the image the intrinsics are for, pixels
uint32 height
uint32 depth_grid_width         # gw: the coarse depth grid, at most 64 x 64 cells
uint32 depth_grid_height        # gh
uint16[] depth_mm               # gh * gw values, row-major: the median depth of each cell, mm; 0 = no reading
