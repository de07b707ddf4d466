"""The tag36h11 codebook, read from Debian's libapriltag (never pasted as a table).

`tag_bits(tag_id)` gives the 8x8 black-bordered pattern of one tag (1 = white,
0 = black; row 0 is the top of the upright tag, column 0 its left), i.e. the
inner part of libapriltag's 10x10 rendering without the outer white ring. The
upright orientation is the one libapriltag's detector reports with corners
p[0..3] = bottom-left, bottom-right, top-right, top-left of the printed tag.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

import numpy as np

NUM_BITS_PER_SIDE = 8      # black border (1 bit) + 6x6 data bits + black border
LIBRARY_NAMES = ("libapriltag.so.3", "libapriltag.so")


class _Family(ctypes.Structure):
    """libapriltag 3.3's `struct apriltag_family` (apriltag.h), field for field."""

    _fields_ = [("ncodes", ctypes.c_uint32),
                ("codes", ctypes.POINTER(ctypes.c_uint64)),
                ("width_at_border", ctypes.c_int),
                ("total_width", ctypes.c_int),
                ("reversed_border", ctypes.c_bool),
                ("nbits", ctypes.c_uint32),
                ("bit_x", ctypes.POINTER(ctypes.c_uint32)),
                ("bit_y", ctypes.POINTER(ctypes.c_uint32)),
                ("h", ctypes.c_uint32),
                ("name", ctypes.c_char_p),
                ("impl", ctypes.c_void_p)]


def _load_library() -> ctypes.CDLL:
    for name in LIBRARY_NAMES + tuple(filter(None, [ctypes.util.find_library("apriltag")])):
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    raise OSError("libapriltag not found: install Debian's libapriltag3 (make setup)")


@functools.lru_cache(maxsize=1)
def _codebook() -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(codes (K,) uint64, bit_x (36,), bit_y (36,), width_at_border) copied from the library."""
    lib = _load_library()
    lib.tag36h11_create.restype = ctypes.POINTER(_Family)
    lib.tag36h11_destroy.argtypes = [ctypes.POINTER(_Family)]
    family_ptr = lib.tag36h11_create()
    try:
        family = family_ptr.contents
        if family.name != b"tag36h11" or family.nbits != 36 or family.reversed_border:
            raise OSError(f"unexpected apriltag family layout: {family.name!r}, "
                          f"{family.nbits} bits")
        codes = np.ctypeslib.as_array(family.codes, shape=(family.ncodes,)).copy()
        bit_x = np.ctypeslib.as_array(family.bit_x, shape=(family.nbits,)).astype(int)
        bit_y = np.ctypeslib.as_array(family.bit_y, shape=(family.nbits,)).astype(int)
        width = int(family.width_at_border)
    finally:
        lib.tag36h11_destroy(family_ptr)
    return codes, bit_x, bit_y, width


def num_tags() -> int:
    """Number of codes in tag36h11 (587)."""
    return len(_codebook()[0])


@functools.lru_cache(maxsize=1024)
def _tag_bits_cached(tag_id: int) -> np.ndarray:
    codes, bit_x, bit_y, width = _codebook()
    code = int(codes[tag_id])
    pattern = np.zeros((width, width), np.uint8)      # the black border stays 0
    # Bit i (most significant first) sits at (bit_x[i], bit_y[i]) counted from the
    # outer corner of the black border, as in libapriltag's apriltag_to_image().
    for i in range(len(bit_x)):
        if code >> (len(bit_x) - 1 - i) & 1:
            pattern[bit_y[i], bit_x[i]] = 1
    pattern.setflags(write=False)
    return pattern


def tag_bits(tag_id: int) -> np.ndarray:
    """The (8, 8) uint8 pattern of tag `tag_id`: 1 white, 0 black; row 0 = top of the tag."""
    if isinstance(tag_id, bool) or not isinstance(tag_id, (int, np.integer)):
        raise TypeError(f"tag_id must be an int, got {type(tag_id).__name__}")
    if not 0 <= tag_id < num_tags():
        raise ValueError(f"tag_id must be in [0, {num_tags()}), got {tag_id}")
    return _tag_bits_cached(int(tag_id))


def all_tag_bits(count: int) -> np.ndarray:
    """Patterns of tags 0..count-1, shape (count, 8, 8)."""
    if not 0 <= count <= num_tags():
        raise ValueError(f"count must be in [0, {num_tags()}], got {count}")
    return np.stack([tag_bits(i) for i in range(count)]) if count else np.zeros((0, 8, 8), np.uint8)
