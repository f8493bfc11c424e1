# A walkthrough node and an unshuffle node matched as the same object by the object encoder.

uint32 walkthrough_node_id      # node id in the walkthrough scene graph
uint32 unshuffle_node_id        # node id in the unshuffle scene graph
float32 object_similarity       # cosine of the two object features (> the match threshold)
float32 scene_similarity        # cosine of the two scene-node features
bool moved                      # scene_similarity < the moved threshold: the object changed place
