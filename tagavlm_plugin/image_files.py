"""Reading one image file with errors that name it; below both :mod:`image_stores` and
:mod:`skybox_renderer`, which each read image files (no import between the two)."""
from __future__ import annotations

import struct
from pathlib import Path

from PIL import Image

from .errors import UserInputError

IMAGE_DECODE_ERRORS = (OSError, SyntaxError, ValueError, TypeError, IndexError, EOFError, struct.error,
                       Image.DecompressionBombError)
"""What PIL raises for a corrupt or truncated file (``UnidentifiedImageError`` is an ``OSError``;
its plugins signal bad chunks with ``SyntaxError`` / ``struct.error``)."""


class ImageStoreError(UserInputError, ValueError):
    """An image file or HDF5 entry that exists but cannot be read; the message names the file (and key)."""


def open_rgb(path: Path) -> Image.Image:
    """Load an image file fully (so no file handle stays open) as RGB."""
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    try:
        with Image.open(path) as img:
            return img.convert("RGB")
    except IMAGE_DECODE_ERRORS as error:
        message = " ".join(str(error).split()) or type(error).__name__
        raise ImageStoreError(f"{path}: not a readable image (corrupt or truncated?): {message}") from None
