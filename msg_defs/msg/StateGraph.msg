# The embodied state graph of one trajectory, or the fusion of the walkthrough and unshuffle graphs.

uint8 PHASE_FUSED = 255                # value of `phase` for a fused walkthrough + unshuffle graph

std_msgs/Header header          # stamp of the latest agent step merged
string episode_id               # episode of this graph
uint8 phase                            # AgentStep phase constant, or PHASE_FUSED
uint32 start_state                     # id of the first state (the shared start of both phases)
float32 position_tolerance_m           # poses closer than this (metres) are the same state
float32 rotation_tolerance_deg         # yaw and horizon each within this (degrees) are the same state
AgentState[] states                    # ordered by id
StateTransition[] transitions          # ordered by source state, then action
