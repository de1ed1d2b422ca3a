"""The ``visfeat`` stage: frames -> visual embeddings in the Poincare ball (no heavy imports here)."""
