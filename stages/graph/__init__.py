"""The ``graph`` stage: per-frame triples -> typed scene graphs (no heavy imports)."""
