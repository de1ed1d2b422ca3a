"""Arrow schemas of every artifact, each with a version that enters the keys."""

from schemas.captions import CAPTIONS
from schemas.embeddings import BALL, EMBEDDINGS, VISFEAT
from schemas.frames import FRAMES
from schemas.graphs import GRAPHS
from schemas.table import TableSchema
from schemas.triples import TRIPLES

__all__ = ["BALL", "CAPTIONS", "EMBEDDINGS", "FRAMES", "GRAPHS", "TRIPLES", "VISFEAT", "TableSchema"]
