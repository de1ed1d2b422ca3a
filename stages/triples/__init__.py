"""The ``triples`` stage: (subject, predicate, object) triples per frame from its caption (HyperDCM III-A, step 2)."""
