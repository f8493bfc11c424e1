# One state of the embodied state graph: an agent pose and the scene-graph nodes visible from it.
# Node ids of the two phases live in different id spaces (one scene graph per phase).

uint32 id                                # state id, 0, 1, 2, ... in creation order
AgentPose pose                           # pose of the state (first pose seen within tolerance)
uint32[] walkthrough_visible_node_ids    # walkthrough scene-graph node ids seen here, ascending
uint32[] unshuffle_visible_node_ids      # unshuffle scene-graph node ids seen here, ascending
