"""gaitpref services: optimizer_worker, learner, robot_bridge, and the operator CLI."""
