# One step of the agent along a trajectory: the action that led to the current pose and the pose itself.
# Published once per camera frame with the same header stamp as that frame.

uint8 PHASE_WALKTHROUGH = 0   # the first trajectory, in the goal configuration of the room
uint8 PHASE_UNSHUFFLE = 1     # the second trajectory, after some objects were moved

std_msgs/Header header        # stamp = stamp of the camera frame taken at this pose
string episode_id             # identifies the room configuration pair; same in both phases
uint8 phase                   # PHASE_WALKTHROUGH or PHASE_UNSHUFFLE
uint32 step_index             # 0 for the first frame of the phase, then +1 per step
string action                 # action that led here (MoveAhead, ..., Pickup, Place); "" at step 0
bool action_success           # false: the action was blocked or invalid and the pose did not change
AgentPose pose                # pose after the action
bool end_of_phase             # true on the last step of the phase
