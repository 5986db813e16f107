"""Every zenoh key expression and every Celery queue / Redis key prefix, in one place."""

from __future__ import annotations

# ---- Celery / Redis (optimizer workers, gait cache) ----------------------------------------
SOLVE_QUEUE = "gaitpref.solve"
CACHE_PREFIX = "gaitpref:gait"

# ---- zenoh (robot bridge, preferences) ------------------------------------------------------
ZENOH_PREFIX = "gaitpref"
