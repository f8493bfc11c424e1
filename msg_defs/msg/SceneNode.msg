# A node of the global scene graph (CSR): one object instance, as tracked across frames.

uint32 id                       # node id, unique within its scene graph; 0, 1, 2, ... in creation order
float32[] feature               # L-dim L2-normalised scene feature (the averaged f(I, r_i, r_i))
float32[] object_feature        # Lo-dim L2-normalised object feature (between-trajectory encoder)
uint32 observation_count        # number of frames whose local node was matched to (or created) this node
uint32 first_step               # step index of the first observation
uint32 last_step                # step index of the latest observation
geometry_msgs/Point position    # metres, room frame: the median of the node's latest 15 valid 3D observations
float32 extent                  # metres: the median extent of the same observations
bool position_valid             # false: never observed with usable depth (position and extent are 0)
