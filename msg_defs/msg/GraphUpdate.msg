# What one frame changed in a global scene graph (the delta of M_CSR), published every frame.
# Applying added_* and replacing updated_* in a copy of revision (revision - 1) gives revision.

std_msgs/Header header          # stamp of the frame (the LocalGraph's stamp)
string episode_id               # episode of the updated graph
uint8 phase                     # AgentStep phase constant
uint32 step_index               # step index of the frame
uint64 revision                 # graph revision after this frame (unchanged for an empty frame)
int32[] assignment              # per local node i (detection order): the global node id it now belongs to
float32[] match_similarity      # per local node: cosine to the matched node; NaN for newly created nodes
SceneNode[] added_nodes         # nodes created by this frame
SceneNode[] updated_nodes       # existing nodes re-observed by this frame, with their new contents
SceneEdge[] added_edges         # edges created by this frame
SceneEdge[] updated_edges       # existing edges re-observed by this frame, with their new contents
