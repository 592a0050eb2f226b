"""The status service: FastAPI app, dashboard page and its assets."""
