"""The MuJoCo room simulator: rooms from a seed, a grid agent, walkthrough/unshuffle episodes, RoomR metrics."""
