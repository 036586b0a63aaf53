"""The app's routers: ``predict``, ``plan``, ``sessions`` (plan outcomes) and ``ops`` (health, readiness,
metrics, models)."""
