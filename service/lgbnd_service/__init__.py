"""L-GBND planning service: FastAPI app, batching, plan jobs, session logs (see docs/service.md)."""

__all__ = ["Settings", "create_app", "serve"]


def __getattr__(name: str):
    # lazy: a worker importing lgbnd_service.redis_queue need not load FastAPI and the app
    if name == "create_app":
        from lgbnd_service.app import create_app

        return create_app
    if name == "Settings":
        from lgbnd_service.config import Settings

        return Settings
    raise AttributeError(name)


def serve(settings=None, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> None:
    """Run the service with uvicorn (blocking)."""
    import uvicorn

    from lgbnd_service.app import create_app
    from lgbnd_service.server import EnvelopeH11Protocol

    uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, http=EnvelopeH11Protocol)
