# The plan to put one moved object back: go to it, pick it up, go to its place, place it.

uint32 walkthrough_node_id      # the object in the walkthrough graph (where it belongs)
uint32 unshuffle_node_id        # the object in the unshuffle graph (where it is now)
bool reachable                  # false: no plan; `reason` says why
string reason                   # "" when reachable
uint32 pickup_state             # state where the unshuffle graph saw the object (valid if reachable)
uint32 place_state              # state where the walkthrough graph saw the object (valid if reachable)
string[] actions_to_object      # navigation actions from the previous object's place state (or start)
string[] actions_to_goal        # navigation actions from pickup_state to place_state
bool pickup_position_valid      # the object's current 3D position is known
geometry_msgs/Point pickup_position  # room frame: where it is (pickup_state is within reach of it if any is)
bool place_position_valid       # the object's goal 3D place is known
geometry_msgs/Point place_position   # room frame: where it belongs (place_state is within reach if any is)
bool pickup_pose_valid          # some state saw the object where it is now
geometry_msgs/Pose pickup_pose  # map frame, z up: where to stand for the Pickup (floor, z 0; heading about z)
bool place_pose_valid           # some state saw the object's goal place
geometry_msgs/Pose place_pose   # map frame: where to stand for the Place
# Execution: actions_to_object, then "Pickup", then actions_to_goal, then "Place". Without grid actions (not
# reachable: a real camera's trajectory has no grid), a navigation stack goes to pickup_pose, picks the
# object at pickup_position, goes to place_pose and places it at place_position.
