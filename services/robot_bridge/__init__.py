"""gaitpref robot_bridge service."""
