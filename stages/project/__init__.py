"""The ``project`` stage: Euclidean embeddings -> Poincare-ball points (no heavy imports here)."""
