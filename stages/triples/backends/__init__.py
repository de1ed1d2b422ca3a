"""Triple backends; :data:`stages.triples.config.TRIPLE_BACKENDS` lists them (imported only when selected)."""
