"""The bit code of BoofCV's ECoCheck board: which dots a white square carries, and which
square (and board) a read dot pattern names.  Written from BoofCV's published description
(ECoCheckCodec, ECoCheckLayout, ECoCheckUtils of BoofCV 0.41); no code of it is used.

Packet of one encoded square (cell c of marker m):
  message  markerBitCount bits of m (most significant first; none with one marker), then
           cellBitCount bits of c (most significant first), then checksum_bits of the
           checksum (least significant first); counts = ceil(log2(number of values)).
  checksum 0xAB xor every consecutive checksum_bits-long chunk of the id bits, each chunk
           read with its first bit least significant; the low checksum_bits kept.
  words    the message bits packed into bytes, bit j of byte k = message bit 8 k + j (zero
           past the end); error_correction e in 1..9 appends E = 2 ceil(D e / 9) Reed-Solomon
           bytes (QR Code's: GF(256) with x^8 + x^4 + x^3 + x^2 + 1, generator roots
           alpha^0 .. alpha^(E-1), message bytes as coefficients highest first), plus one more
           byte per 8 bits the grid would otherwise leave unused.  e = 0: the message alone.
  grid     N x N bits, N = ceil(sqrt(packet bits)); unused bits are 0.  A snake visits the
           cells: bands of 4 rows, top band first; inside a band column by column (the
           first band left to right, then alternating), each column top to bottom or bottom
           to top in turn, a band's first column top to bottom.  The cell of row-major index
           p shows the packet bit whose number is the row-major index of the snake's p-th
           cell (BoofCV's bitOrder, applied this way round).  A bit 1 is a black dot.

Decoding is the nearest valid packet: a read N x N grid, in each of its 4 rotations, is
compared with the packets of every (marker, cell); it names a cell when it differs from that
packet in at most E / 2 bytes (what Reed-Solomon corrects; none without error correction) and
no rotation of it is that close to another packet.  The checksum is implied: only packets of
valid ids are compared.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import numpy as np

#: ECoCheck's checksum seed and the limits BoofCV allows.
CHECKSUM_SEED = 0xAB
MAX_ERROR_CORRECTION = 9
MAX_CHECKSUM_BITS = 8
#: QR Code's primitive polynomial of GF(256).
GF_PRIMITIVE = 0x11D
WORD_BITS = 8


@functools.lru_cache(maxsize=1)
def _gf_tables() -> tuple[np.ndarray, np.ndarray]:
    """(exp (512,), log (256,)) of GF(256) with generator 2 (exp doubled: no modulo)."""
    exp = np.zeros(512, int)
    log = np.zeros(256, int)
    value = 1
    for power in range(255):
        exp[power] = value
        log[value] = power
        value <<= 1
        if value & 0x100:
            value ^= GF_PRIMITIVE
    exp[255:510] = exp[:255]
    return exp, log


def _gf_mul(a: int, b: int) -> int:
    if a == 0 or b == 0:
        return 0
    exp, log = _gf_tables()
    return int(exp[log[a] + log[b]])


def rs_generator(num_ecc: int) -> list[int]:
    """Coefficients (highest degree first, monic) of prod_{i < num_ecc} (x - alpha^i)."""
    exp, _ = _gf_tables()
    poly = [1]
    for i in range(num_ecc):
        root = int(exp[i])
        # (poly) * (x + root): in GF(2^8) minus is plus
        poly = [a ^ _gf_mul(b, root) for a, b in zip(poly + [0], [0] + poly)]
    return poly


def rs_remainder(message: list[int], num_ecc: int) -> list[int]:
    """The num_ecc Reed-Solomon bytes of message (bytes, highest coefficient first): the
    remainder of message(x) x^num_ecc divided by the generator, highest first."""
    generator = rs_generator(num_ecc)
    work = list(message) + [0] * num_ecc
    for i in range(len(message)):
        lead = work[i]
        if lead:
            for j in range(1, len(generator)):
                work[i + j] ^= _gf_mul(generator[j], lead)
    return work[len(message):]


def bits_for(count: int) -> int:
    """ceil(log2(count)) bits to number count values (0 for a single value)."""
    return 0 if count <= 1 else math.ceil(math.log2(count))


def snake_order(n: int) -> np.ndarray:
    """(n, n) int: when the snake (module docstring) visits every cell of the n x n grid."""
    order = np.zeros((n, n), int)
    k = 0
    for band, top in enumerate(range(0, n, 4)):
        rows = list(range(top, min(n, top + 4)))
        cols = range(n) if band % 2 == 0 else range(n - 1, -1, -1)
        for step, col in enumerate(cols):
            for row in (rows if step % 2 == 0 else rows[::-1]):
                order[row, col] = k
                k += 1
    return order


@dataclasses.dataclass(frozen=True)
class Codec:
    """The packet layout for num_markers markers of num_cells encoded squares each."""

    num_markers: int
    num_cells: int
    error_correction: int = 3
    checksum_bits: int = 6

    @property
    def marker_bits(self) -> int:
        return bits_for(self.num_markers)

    @property
    def cell_bits(self) -> int:
        return bits_for(self.num_cells)

    @property
    def message_bits(self) -> int:
        return self.marker_bits + self.cell_bits + self.checksum_bits

    @property
    def data_words(self) -> int:
        return -(-self.message_bits // WORD_BITS)

    @functools.cached_property
    def _layout(self) -> tuple[int, int]:
        """(ECC words, grid side N)."""
        if self.error_correction == 0:
            return 0, math.ceil(math.sqrt(self.message_bits))
        ecc = 2 * math.ceil(self.data_words * self.error_correction / MAX_ERROR_CORRECTION)
        packet = (self.data_words + ecc) * WORD_BITS
        n = math.ceil(math.sqrt(packet))
        return ecc + (n * n - packet) // WORD_BITS, n

    @property
    def ecc_words(self) -> int:
        return self._layout[0]

    @property
    def grid_side(self) -> int:
        return self._layout[1]

    @property
    def correctable_words(self) -> int:
        """Bytes of a packet Reed-Solomon repairs (0: a read must be exact)."""
        return self.ecc_words // 2

    def checksum(self, id_bits: list[int]) -> int:
        if self.checksum_bits == 0:
            return 0
        value = CHECKSUM_SEED
        for start in range(0, len(id_bits), self.checksum_bits):
            chunk = id_bits[start:start + self.checksum_bits]
            value ^= sum(bit << i for i, bit in enumerate(chunk))
        return value & ((1 << self.checksum_bits) - 1)

    def packet(self, marker: int, cell: int) -> np.ndarray:
        """(N * N,) uint8 bits of the packet of (marker, cell)."""
        def msb_first(value, count):
            return [(value >> (count - 1 - i)) & 1 for i in range(count)]
        ids = msb_first(marker, self.marker_bits) + msb_first(cell, self.cell_bits)
        check = self.checksum(ids)
        message = ids + [(check >> i) & 1 for i in range(self.checksum_bits)]
        bits = np.zeros(self.grid_side ** 2, np.uint8)
        if self.ecc_words == 0:
            bits[:len(message)] = message
            return bits
        padded = message + [0] * (self.data_words * WORD_BITS - len(message))
        words = [sum(b << j for j, b in enumerate(padded[k:k + WORD_BITS]))
                 for k in range(0, len(padded), WORD_BITS)]
        for k, word in enumerate(words + rs_remainder(words, self.ecc_words)):
            bits[k * WORD_BITS:(k + 1) * WORD_BITS] = [(word >> j) & 1 for j in range(WORD_BITS)]
        return bits

    def grid(self, marker: int, cell: int) -> np.ndarray:
        """(N, N) uint8 dots (1 black) of (marker, cell), row 0 at the top of the square."""
        return self.packet(marker, cell)[self.bit_of_cell]

    @functools.cached_property
    def bit_of_cell(self) -> np.ndarray:
        """(N, N) int: the packet bit every grid cell shows (module docstring)."""
        n = self.grid_side
        return np.argsort(snake_order(n).ravel()).reshape(n, n)

    @functools.cached_property
    def all_grids(self) -> np.ndarray:
        """(num_markers * num_cells, N, N) uint8: grid(m, c) at row m * num_cells + c."""
        return np.stack([self.grid(m, c) for m in range(self.num_markers)
                         for c in range(self.num_cells)])

    def word_of_cell(self) -> np.ndarray:
        """(N, N) int: the packet byte every grid cell belongs to (-1: unused bit)."""
        words = np.arange(self.grid_side ** 2) // WORD_BITS
        used = (self.data_words + self.ecc_words) * WORD_BITS if self.ecc_words else \
            self.message_bits
        words = np.where(np.arange(words.size) < used, words, -1)
        return words[self.bit_of_cell]


class Reading(NamedTuple):
    """A decoded square: marker and cell (-1 when nothing is certain), how many quarter turns
    counter-clockwise the read grid was turned to match, the packet bytes repaired, and why
    nothing was certain ("" when decoded)."""

    marker: int
    cell: int
    turns: int
    repaired: int
    problem: str = ""


def decode(codec: Codec, read: np.ndarray) -> Reading:
    """The (marker, cell) whose packet a read grid (N, N) of 0/1 (1 black, row 0 at the top of
    the square as seen) names, in one of its 4 rotations (module docstring)."""
    n = codec.grid_side
    words = codec.word_of_cell()
    num_words = int(words.max()) + 1
    candidates = codec.all_grids                                   # (K, N, N)
    best: list[tuple[int, int, int]] = []                          # (repaired, index, turns)
    for turns in range(4):
        turned = np.rot90(read, turns)
        differ = (candidates != turned[None]) & (words >= 0)[None]
        if num_words:
            bad = np.zeros((len(candidates), num_words), bool)
            for w in range(num_words):
                bad[:, w] = differ[:, words == w].any(axis=1)
            repaired = bad.sum(axis=1)
        else:
            repaired = np.zeros(len(candidates), int)
        for index in np.flatnonzero(repaired <= codec.correctable_words):
            best.append((int(repaired[index]), int(index), turns))
    if n == 0 or not best:
        return Reading(-1, -1, 0, 0, "no valid packet within the error correction")
    if len(best) > 1:
        return Reading(-1, -1, 0, 0, f"{len(best)} packets are equally close")
    repaired, index, turns = best[0]
    marker, cell = divmod(index, codec.num_cells)
    return Reading(marker, cell, turns, repaired)
