"""Recording readers, one module per format, behind :class:`base.RecordingReader`; :mod:`.formats` lists them."""
