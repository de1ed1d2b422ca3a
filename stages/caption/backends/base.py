"""What a caption backend is."""

from __future__ import annotations

from typing import Any, Protocol


class CaptionBackend(Protocol):
    name: str

    def caption_batch(self, images: list[bytes]) -> list[str | None]:
        """One caption per encoded image (JPEG/PNG bytes), in order; ``None``
        where the backend gave up on that image after its own retries. Errors
        the user must fix (bad model path, unreachable server) raise a
        :class:`~pipeline.errors.HyperdcmError` instead."""
        ...

    def describe_info(self) -> dict[str, Any]:
        """Backend, model id/revision, prompt: recorded in the entry's manifest."""
        ...

    def close(self) -> None: ...
