"""gaitpref optimizer_worker service."""
