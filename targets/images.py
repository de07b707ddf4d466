"""The one image reader of rigcal: every command and detector reads image files through
`read_image`, so a file that is missing, not an image, truncated, absurdly large or of an
unsupported pixel type gives an InputError naming the file, never a cv2.error or a None.

Sizes are checked twice: from the header before decoding (PNG, JPEG, BMP, PNM: a header
that claims 100000 x 100000 pixels is refused without allocating the pixels), and on the
decoded image for the other formats OpenCV reads (whose own limit, 2^30 pixels, raises
cv2.error, turned into an InputError too).

    >>> grey = read_image("cam0/0001.png")               # (H, W) uint8
    >>> raw = read_image("cam0/0001.png", grey=False)    # (H, W) or (H, W, 3), uint8 or uint16
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from rigcal.errors import InputError

#: Largest width or height accepted (px), in images and in the image sizes of files: the
#: largest sensors are ~15000 px wide, so a bigger number is a damaged file.
MAX_IMAGE_SIDE = 1 << 15
#: Largest number of pixels accepted (268 Mpx: 256 MiB grey, 768 MiB colour decoded).
MAX_IMAGE_PIXELS = 1 << 28
#: Smallest width or height (px) of an image any detector can use.
MIN_IMAGE_SIDE = 8

_DEPTH_NAMES = {np.dtype(np.int8): "8-bit signed", np.dtype(np.int16): "16-bit signed",
                np.dtype(np.int32): "32-bit integer", np.dtype(np.float16): "16-bit float",
                np.dtype(np.float32): "32-bit float", np.dtype(np.float64): "64-bit float"}


def check_image_size(width: int, height: int, *, source: str, field: str | None = None,
                     minimum: int = 1) -> None:
    """InputError naming `source` (and `field`) unless minimum <= width, height <=
    MAX_IMAGE_SIDE and width * height <= MAX_IMAGE_PIXELS."""
    if min(width, height) < minimum:
        raise InputError(f"is {width}x{height} pixels: too small (at least "
                         f"{minimum}x{minimum})", source=source, field=field)
    if max(width, height) > MAX_IMAGE_SIDE or width * height > MAX_IMAGE_PIXELS:
        raise InputError(f"claims {width}x{height} pixels: larger than rigcal reads "
                         f"({MAX_IMAGE_SIDE} px a side, {MAX_IMAGE_PIXELS} pixels), a damaged "
                         "or wrong file", source=source, field=field)


def read_image(path: str | os.PathLike, *, grey: bool = True) -> np.ndarray:
    """The pixels of an image file.

    grey=True:  (H, W) uint8 (colour converted with OpenCV's weights, 16-bit scaled to 8).
    grey=False: (H, W) or (H, W, 3) BGR, uint8 or uint16 as stored (alpha dropped).
    InputError naming the file when it cannot be read, is no image OpenCV decodes, its size
    is outside check_image_size's limits, or its pixels are not 8- or 16-bit unsigned.
    """
    import cv2  # here, not at the top: rig-file readers use the size limits without cv2
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the image: {exc.strerror or exc}", source=source) from None
    claimed = header_size(data)
    if claimed is not None:   # before decoding: the decoder would allocate what it claims
        check_image_size(*claimed, source=source, minimum=MIN_IMAGE_SIDE)
    image = _decode(cv2, data, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_UNCHANGED, source)
    if image is None and grey:
        # The grey decoder gives up on some pixel types (32-bit TIFFs): decoded as stored,
        # _supported_pixels names the type.
        stored = _decode(cv2, data, cv2.IMREAD_UNCHANGED, source)
        if stored is not None:
            _supported_pixels(stored, source)
    if image is None:
        raise InputError("not an image OpenCV can read (unknown format, or damaged)",
                         source=source)
    height, width = image.shape[:2]
    check_image_size(width, height, source=source, minimum=MIN_IMAGE_SIDE)
    return _supported_pixels(image, source)


def _decode(cv2, data: bytes, flags: int, source: str) -> np.ndarray | None:
    """cv2.imdecode of the file's bytes (None when OpenCV cannot); its cv2.error (e.g. its
    own size limit) as an InputError naming the file."""
    if not data:
        return None
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        reason = getattr(exc, "err", "") or str(exc).strip() or "decoder error"
        raise InputError(f"cannot decode the image ({reason})", source=source) from None


def _supported_pixels(image: np.ndarray, source: str) -> np.ndarray:
    """(H, W[, C]) decoded pixels -> (H, W) or (H, W, 3), uint8 or uint16; InputError for
    other pixel types (float or signed TIFFs, ...)."""
    if image.dtype not in (np.uint8, np.uint16):
        depth = _DEPTH_NAMES.get(image.dtype, str(image.dtype))
        raise InputError(f"has {depth} pixels: rigcal reads 8- and 16-bit images", source=source)
    if image.ndim == 3 and image.shape[2] == 4:
        return np.ascontiguousarray(image[..., :3])      # BGRA -> BGR
    if image.ndim == 3 and image.shape[2] == 2:    # grey + alpha
        return np.ascontiguousarray(image[..., 0])
    if image.ndim == 3 and image.shape[2] == 1:
        return np.ascontiguousarray(image[..., 0])
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3):
        return image
    raise InputError(f"has pixels of shape {image.shape[2:]}: rigcal reads grey or colour "
                     "images", source=source)


# ----------------------------------------------------------------------------- headers

def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the header of a PNG, JPEG, BMP or PNM file's bytes; None for
    other formats, or when the header is too damaged to tell (the decoder then decides)."""
    for sniff in (_png_size, _jpeg_size, _bmp_size, _pnm_size):
        try:
            size = sniff(data)
        except (struct.error, ValueError, IndexError):
            return None
        if size is not None:
            return size
    return None


def _png_size(data: bytes) -> tuple[int, int] | None:
    # Signature, then the IHDR chunk: length, "IHDR", width, height (big-endian).
    if not data.startswith(b"\x89PNG\r\n\x1a\n") or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


# JPEG start-of-frame markers (baseline, progressive, lossless, ...; not DHT/JPG/DAC).
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    if not data.startswith(b"\xff\xd8"):
        return None
    offset = 2
    while offset + 4 <= len(data):
        if data[offset] != 0xFF:
            return None
        marker = data[offset + 1]
        if marker == 0xFF:                      # fill byte
            offset += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # stand-alone markers
            offset += 2
            continue
        length = struct.unpack(">H", data[offset + 2:offset + 4])[0]
        if marker in _JPEG_SOF:
            height, width = struct.unpack(">HH", data[offset + 5:offset + 9])
            return width, height
        offset += 2 + length
    return None


def _bmp_size(data: bytes) -> tuple[int, int] | None:
    if not data.startswith(b"BM") or len(data) < 26:
        return None
    if struct.unpack("<I", data[14:18])[0] == 12:       # OS/2 BITMAPCOREHEADER
        width, height = struct.unpack("<HH", data[18:22])
    else:
        width, height = struct.unpack("<ii", data[18:26])
    return abs(width), abs(height)                      # negative height: top-down rows


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 2 or data[:1] != b"P" or data[1:2] not in b"123456":
        return None
    tokens: list[bytes] = []
    for line in data[2:512].splitlines():
        tokens += line.split(b"#", 1)[0].split()
        if len(tokens) >= 2:
            return int(tokens[0]), int(tokens[1])
    return None
