# The rearrangement plan for all moved objects, from the fused state graph.

std_msgs/Header header          # stamp: when the plan was made
string episode_id               # episode whose fused state graph was planned over
uint32 start_state              # state id in the fused state graph the plan starts from
ObjectPlan[] objects            # reachable objects in execution order, then the unreachable ones
string[] actions                # the whole executable sequence for the reachable objects
