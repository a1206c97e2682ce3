"""Lossless PNG encoding and decoding of ``uint8 [H, W, C]`` frames (C = 1 grayscale, 3 RGB)."""

from __future__ import annotations

import cv2
import numpy as np

# Speckle images barely have repeated strings for zlib's matcher; Huffman-only coding after
# the PNG "Sub" filter is ~40% faster to encode and ~30% faster to decode than zlib level 1,
# and ~9% smaller (bench/bench_data.py). Needs OpenCV >= 4.10 for the filter flag.
_FAST_PNG = ([cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
             + ([cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB] if hasattr(cv2, "IMWRITE_PNG_FILTER") else []))


def encode_png(image: np.ndarray, compression: int = 1, fast: bool = True) -> bytes:
    """PNG bytes of ``image`` (``uint8 [H, W, 1|3]``, RGB order for 3 channels). Always lossless.

    ``fast`` uses Huffman-only coding with the Sub filter (see above; ``compression`` is then
    irrelevant); otherwise zlib at level ``compression`` 0..9 (higher: smaller, slower).
    """
    if not 0 <= compression <= 9:
        raise ValueError(f"PNG compression must be 0..9, got {compression}")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (1, 3):
        raise ValueError(f"expected uint8 [H, W, 1|3], got {image.dtype} {list(image.shape)}")
    # OpenCV takes BGR; PNG files carry RGB, so swap to keep RGB arrays RGB in the file.
    img = image[:, :, 0] if image.shape[2] == 1 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(compression)] + (_FAST_PNG if fast else [])
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:
        raise RuntimeError(f"OpenCV failed to PNG-encode an image of shape {list(image.shape)}")
    return buf.tobytes()


def decode_png(data: bytes, channels: int | None = None) -> np.ndarray:
    """Decode PNG (or any format OpenCV reads) bytes to ``uint8 [H, W, C]``.

    ``channels`` (1 or 3) converts to that many channels; ``None`` keeps the file's.
    """
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise ValueError("image bytes could not be decoded (corrupt or not an image)")
    if arr.dtype != np.uint8:
        raise ValueError(f"only 8-bit images are supported, got {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[:, :, None]
    elif arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    else:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    if channels is not None and arr.shape[2] != channels:
        if channels == 1:
            arr = cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY)[:, :, None]
        elif channels == 3:
            arr = np.repeat(arr, 3, axis=2)
        else:
            raise ValueError(f"channels must be 1 or 3, got {channels}")
    return arr
