"""The app's routers: ``predict``, ``plan`` and ``ops`` (health, readiness, metrics, models)."""
