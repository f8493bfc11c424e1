# A node of the global scene graph (CSR): one object instance, as tracked across frames.

uint32 id                       # node id, unique within its scene graph; 0, 1, 2, ... in creation order
float32[] feature               # L-dim L2-normalised scene feature (the averaged f(I, r_i, r_i))
float32[] object_feature        # Lo-dim L2-normalised object feature (between-trajectory encoder)
uint32 observation_count        # number of frames whose local node was matched to (or created) this node
uint32 first_step               # step index of the first observation
uint32 last_step                # step index of the latest observation
