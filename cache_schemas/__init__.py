"""The versioned cache contract between stage one and stage two (imports nothing of the project)."""

from cache_schemas.reader import Cache, open_cache
from cache_schemas.v2 import SCHEMA_VERSION
from cache_schemas.validate import CacheError

__all__ = ["Cache", "CacheError", "SCHEMA_VERSION", "open_cache"]
