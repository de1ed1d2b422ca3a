"""Caption backends, one module each; :data:`stages.caption.config.CAPTION_BACKENDS` lists them.

Backend modules are imported only when selected, so the heuristic default
never imports torch or opens a socket.
"""
