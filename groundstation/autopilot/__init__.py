"""ACT autopilot: the paper's EE-centric policy learning (train, evaluate, fly). See README."""
