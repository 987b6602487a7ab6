"""GameAD in Bench2Drive's CARLA leaderboard: the agent (agent.py), its rig and calibration (rig.py), GNSS and route
commands (route.py), and the bridge that plays CARLA for the agent from our own world (bridge.py). See
docs/bench2drive.md."""
