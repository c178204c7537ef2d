"""A small client for the Photofield HTTP API (api-spec/openapi.yaml): typed models generated from the spec
(`models.py`, by scripts/gen_client.py) and a thin `Client` over httpx. It imports nothing of the server."""

from photofield_client.client import ApiError, Client, Event
from photofield_client.config import resolve_server, resolve_token

__all__ = ["ApiError", "Client", "Event", "resolve_server", "resolve_token"]
