# A directed transition of the embodied state graph.

uint32 source_state     # AgentState id before the action
uint32 target_state     # AgentState id after the action
string action           # navigation action name (MoveAhead, MoveBack, ..., LookDown, Crouch, Stand)
bool inferred           # true: not executed, added as the inverse of an executed action
