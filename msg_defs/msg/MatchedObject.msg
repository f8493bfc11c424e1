# A walkthrough node and an unshuffle node matched as the same object by the object encoder.

uint32 walkthrough_node_id      # node id in the walkthrough scene graph
uint32 unshuffle_node_id        # node id in the unshuffle scene graph
float32 object_similarity       # cosine of the two object features (> the match threshold)
float32 scene_similarity        # cosine of the two scene-node features
bool moved                      # the object changed place (by `evidence`)
string evidence                 # "scene-feature" (paper: scene_similarity < moved threshold), "displaced"
                                # (matched in place, displacement above the moved distance) or
                                # "gone-appeared" (its old place seen empty, paired with one that appeared)
bool positions_valid            # both positions below are known (room frame, metres)
geometry_msgs/Point walkthrough_position  # where it was in the walkthrough
geometry_msgs/Point unshuffle_position    # where it is in the unshuffle
float32 displacement_m          # distance between the two (NaN when not positions_valid)
int32 walkthrough_place_views   # unshuffle views that saw the walkthrough place (-1: not counted)
int32 unshuffle_place_views     # walkthrough views that saw the unshuffle place (-1: not counted)
int32 walkthrough_free_views    # of those, views that saw free space there (-1: not counted)
int32 unshuffle_free_views      # the same for the unshuffle place (-1: not counted)
