"""The API's routes, one module a group, each an ``APIRouter`` (docs/api.md)."""
