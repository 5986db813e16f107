"""gaitpref learner service."""
