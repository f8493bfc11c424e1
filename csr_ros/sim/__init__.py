"""MuJoCo room simulator: seeded rooms, a grid agent, walkthrough/unshuffle episodes and RoomR metrics."""
