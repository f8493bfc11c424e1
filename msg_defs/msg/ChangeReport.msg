# Walkthrough vs unshuffle comparison: which objects moved (paper Sec. 4.2).

std_msgs/Header header          # stamp: when the comparison was made
string episode_id               # episode whose walkthrough and unshuffle graphs were compared
uint64 walkthrough_revision             # revision of the walkthrough graph compared
uint64 unshuffle_revision               # revision of the unshuffle graph compared
float32 object_match_threshold          # object-feature cosine a pair must exceed to match (0.4)
float32 moved_threshold                 # scene-feature cosine below which a matched pair moved (0.8)
string method                           # "scene-feature" (the paper's rule) or "geometric" (3D positions)
MatchedObject[] matches                 # ordered by walkthrough_node_id
uint32[] unmatched_walkthrough_node_ids # walkthrough nodes with no unshuffle match, ascending
uint32[] unmatched_unshuffle_node_ids   # unshuffle nodes with no walkthrough match, ascending
uint32[] gone_walkthrough_node_ids      # unmatched and their place seen empty, but paired with nothing
uint32[] appeared_unshuffle_node_ids    # unmatched and their place seen empty before, paired with nothing
