"""The ``embed`` stage: scene graphs -> fixed R-GCN embeddings (no heavy imports here)."""
