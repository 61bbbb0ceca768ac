"""Image bytes: deterministic PNG, JPEG above a size budget, MIME type from the bytes.

PNG bytes carry no timestamp or other metadata (Pillow writes none unless asked), so the same
pixels always give the same bytes and the same cache key.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"


def encode_png(rgb: np.ndarray, compress_level: int = 1) -> bytes:
  """[H,W,3] uint8 -> PNG bytes (fast zlib level: rendered maps compress well anyway)."""
  buf = io.BytesIO()
  Image.fromarray(np.ascontiguousarray(rgb, np.uint8), "RGB").save(
      buf, format="PNG", compress_level=compress_level)
  return buf.getvalue()


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
  buf = io.BytesIO()
  Image.fromarray(np.ascontiguousarray(rgb, np.uint8), "RGB").save(
      buf, format="JPEG", quality=quality, optimize=False)
  return buf.getvalue()


def decode(data: bytes) -> np.ndarray:
  """PNG/JPEG bytes -> [H,W,3] uint8."""
  with Image.open(io.BytesIO(data)) as im:
    return np.asarray(im.convert("RGB"))


def mime_type(data: bytes) -> str:
  """The MIME type the bytes are ("image/png" or "image/jpeg"); anything else is an error."""
  if data.startswith(PNG_MAGIC):
    return "image/png"
  if data.startswith(JPEG_MAGIC):
    return "image/jpeg"
  raise ValueError(f"image bytes are neither PNG nor JPEG (they start {data[:8]!r})")


def size_of(data: bytes) -> tuple[int, int]:
  """(width, height) of encoded bytes, read from the header."""
  with Image.open(io.BytesIO(data)) as im:
    return im.size


def encode_within(rgb: np.ndarray, max_bytes: int, max_side: int = 0) -> bytes:
  """PNG when it fits `max_bytes`, else JPEG, downscaled by halves until it fits.

  `max_side` > 0 first downscales so that neither side exceeds it (providers resize larger
  images anyway, and bill the tiles). `max_bytes` <= 0 means no byte budget.
  """
  rgb = np.asarray(rgb, np.uint8)
  if max_side > 0 and max(rgb.shape[:2]) > max_side:
    rgb = _resize(rgb, max_side / max(rgb.shape[:2]))
  png = encode_png(rgb)
  if max_bytes <= 0 or len(png) <= max_bytes:
    return png
  while True:
    jpeg = encode_jpeg(rgb)
    if len(jpeg) <= max_bytes or min(rgb.shape[:2]) <= 16:
      return jpeg
    rgb = _resize(rgb, 0.5)


def _resize(rgb: np.ndarray, scale: float) -> np.ndarray:
  h, w = rgb.shape[:2]
  size = (max(1, round(w * scale)), max(1, round(h * scale)))
  return np.asarray(Image.fromarray(rgb, "RGB").resize(size, Image.Resampling.BILINEAR))


def fit_request(images: tuple[bytes, ...], max_total_bytes: int) -> tuple[bytes, ...]:
  """The images of one request within `max_total_bytes` together (<= 0: no limit).

  When they are larger, each is re-encoded within an equal share of the budget (JPEG,
  downscaled by halves as needed), so a request with many frames and crops still fits the
  provider's inline limit.
  """
  total = sum(len(b) for b in images)
  if max_total_bytes <= 0 or total <= max_total_bytes:
    return images
  share = max_total_bytes // len(images)
  return tuple(b if len(b) <= share else encode_within(decode(b), share) for b in images)
