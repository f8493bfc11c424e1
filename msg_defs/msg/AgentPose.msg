# Pose of the agent's camera on the floor plane of the room (world) frame.

float64 x             # metres, room frame
float64 y             # metres, room frame (the floor plane is x-y; height is fixed by the robot)
float64 yaw_deg       # heading, degrees, counter-clockwise from +x, in [0, 360)
float64 horizon_deg   # camera pitch, degrees, positive looking down (AI2-THOR convention), e.g. -30..60
bool crouching        # true: the camera is lower than standing (AI2-THOR's Crouch / Stand); false for real data
