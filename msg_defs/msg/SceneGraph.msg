# A full snapshot of one global scene graph (one per episode and phase).

uint8 AVERAGING_EMA = 0         # matched features: normalise((old + new) / 2) (official CSR code)
uint8 AVERAGING_MEAN = 1        # matched features: normalise(sum of observations) (count-weighted mean)
uint8 AVERAGING_FIRST = 2       # matched features frozen at first sight (the No-Update baseline)

std_msgs/Header header          # stamp of the latest frame merged into the graph
string episode_id               # episode of this graph
uint8 phase                     # AgentStep phase constant
uint64 revision                 # +1 for every non-empty frame merged; 0 for an empty graph
uint32 feature_dim              # L of every node and edge feature
uint32 object_feature_dim       # Lo of every object feature
float32 match_threshold         # cosine a local node must strictly exceed to match (0.5 in the paper)
uint8 averaging                 # AVERAGING_EMA, AVERAGING_MEAN or AVERAGING_FIRST
SceneNode[] nodes               # ordered by id
SceneEdge[] edges               # in insertion order
# M_CSR's 3D gate (nodes with positions): score = cosine - distance_weight * distance, refused beyond
# max(gate_m, gate_extent_factor * extent), a match above geometric_match_threshold.
bool geometric_matching         # false: appearance only (the paper's matching)
float32 geometric_match_threshold  # within the gate, a match above this score (0 when not geometric)
float32 distance_weight         # per metre
float32 gate_m                  # metres
float32 gate_extent_factor      # the gate grows with the smaller object's extent times this
float32 wide_gate_extent_factor # beyond the gate, within this times the larger extent (0: off) ...
float32 wide_match_threshold    # ... a pair still matches above this cosine ...
float32 wide_min_extent_m       # ... when the larger extent is at least this (metres)
float32 wide_min_smaller_extent_m  # ... and the smaller at least this (metres)
CameraView[] views              # the camera views of the frames merged (with depth), oldest first
