"""The ``caption`` stage: one natural-language caption per frame (HyperDCM III-A, step 1)."""
