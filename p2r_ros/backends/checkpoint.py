"""torch for the learned backends, and reading a weights file that this package wrote, with one-line errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from p2r_ros.errors import BackendError


def require_torch(backend: str) -> Any:
    """The torch module, or a :class:`BackendError` saying that ``backend`` needs it and how to install it."""
    try:
        import torch
    except ImportError as err:
        msg = f'the {backend} needs torch: pip install torch==2.13.0 (the CPU wheel is enough)'
        raise BackendError(msg) from err
    return torch


def read_checkpoint(path: str | Path, *, what: str, kind: str, fmt: str, hint: str) -> dict[str, Any]:
    """The dict in a torch weights file of format ``fmt`` (read with ``weights_only=True``, so no code runs).

    Every failure is one :class:`BackendError` line naming ``what`` (``kind`` for a file of another format) and
    ``path`` and ending with ``hint``;
    torch's own message (which suggests an unsafe way to load the file) is not passed on.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise BackendError(f'{what} {path} not found; {hint}')
    try:
        blob = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:
        msg = f'{what} {path} are unreadable: not a weights file written by p2r-train, or damaged ({type(err).__name__}); {hint}'
        raise BackendError(msg) from None
    if not isinstance(blob, dict) or blob.get('format') != fmt:
        raise BackendError(f'{path} is not a p2r {kind} file (format {fmt}); {hint}')
    return blob
