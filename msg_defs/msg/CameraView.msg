# Where the camera was when one frame was taken, and a coarse image of what it saw: the evidence change
# detection uses to decide whether a place was seen (in view, and the depth there not nearer than it).

bool valid                      # false: the frame had no depth or no camera pose; every other field is empty
string frame_id                 # frame of `pose` and of the detections' positions (the room frame, "room")
geometry_msgs/Pose pose         # the camera optical frame (x right, y down, z forward) in frame_id
float64 fx                      # focal length along x, pixels (CameraInfo K[0]), of the full image
float64 fy                      # focal length along y, pixels (K[4])
float64 cx                      # principal point x, pixels (K[2]; pixel edges: the image spans [0, width])
float64 cy                      # principal point y, pixels (K[5])
uint32 width                    # size of the image the intrinsics are for, pixels
uint32 height                   # image height, pixels
uint32 depth_grid_width         # gw: the coarse depth grid, at most 64 x 64 cells
uint32 depth_grid_height        # gh
uint16[] depth_mm               # gh * gw values, row-major: the median depth of each cell, mm; 0 = no reading
