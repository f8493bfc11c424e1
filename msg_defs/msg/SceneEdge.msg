# A directed edge (source -> target) of the global scene graph: the averaged relation feature
# f(I, r_source, r_target) over all frames in which both ends were seen together.

uint32 source_id                # SceneNode id of the first box of the pair
uint32 target_id                # SceneNode id of the second box of the pair (!= source_id)
float32[] feature               # L-dim L2-normalised edge feature
uint32 observation_count        # number of frames in which both ends were seen
uint32 first_step               # step index of the first observation
uint32 last_step                # step index of the latest observation
