"""L-GBND planning service: FastAPI app, batching, plan jobs, session logs (see README, "Planning service")."""

from lgbnd_service.app import create_app
from lgbnd_service.config import Settings

__all__ = ["Settings", "create_app", "serve"]


def serve(settings: Settings | None = None, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> None:
    """Run the service with uvicorn (blocking)."""
    import uvicorn

    from lgbnd_service.server import EnvelopeH11Protocol

    uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, http=EnvelopeH11Protocol)
