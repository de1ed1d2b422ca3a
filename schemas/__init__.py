"""Arrow schemas of every artifact, each with a version that enters the keys."""

from schemas.captions import CAPTIONS
from schemas.frames import FRAMES
from schemas.table import TableSchema
from schemas.triples import TRIPLES

__all__ = ["CAPTIONS", "FRAMES", "TRIPLES", "TableSchema"]
