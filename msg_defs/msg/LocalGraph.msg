# The local scene graph of one frame: detections plus the CSR encoder's features (paper Sec. 3.1).
# n = number of detections. Features are L2-normalised float32, row-major flat arrays.
# Edge ordering: the ordered pairs (i, j) with i != j, row-major: for i in 0..n-1, for j in 0..n-1,
# skipping j == i. The row of (i, j) is i * (n - 1) + j - (1 if j > i else 0).

std_msgs/Header header          # stamp and frame_id of the image the graph was computed from
string episode_id               # from the matching AgentStep when known, else ""
uint8 phase                     # AgentStep phase constant, when known
uint32 step_index               # AgentStep step index, when known
DetectionArray detections       # the n detections, node i = detections[i]
uint32 feature_dim              # L, length of one node or edge feature (512 in the paper)
uint32 object_feature_dim       # Lo, length of one object feature (embedding + 192 with the encoder's colour_weight > 0)
float32[] node_features         # n * L values: node i = f(I, r_i, r_i), row i
float32[] edge_features         # n * (n - 1) * L values: edge (i, j) = f(I, r_i, r_j), ordering above
float32[] object_features       # n * Lo values: object feature of node i, row i (object encoder, plus colour signature)
