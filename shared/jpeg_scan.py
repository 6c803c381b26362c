"""Whether a sequential JPEG's entropy-coded data codes every block its frame header promises.

A JPEG cut short and given an end-of-image marker again (``FF D9``) decodes
without an error: libjpeg fills the missing blocks with flat colour and only
warns. ``scan_completeness`` catches it by walking the Huffman codes of each
scan, block by block, without any inverse DCT: a scan is complete when it
codes all of its minimum coded units (MCUs) before its data ends.

The walk (ITU-T T.81, annex F.2.2) covers the sequential Huffman processes
(SOF0 baseline, SOF1 extended). Per block it reads the DC magnitude category
and skips its bits, then run/size AC symbols up to the end-of-block symbol or
the 64th coefficient. ``FF 00`` in the data is a stuffed ``FF`` byte; a
restart marker (``FF D0``..``FF D7``) is expected after each restart interval
and resets the bit reader to a byte boundary; any other marker ends the data.
Other frame types (progressive, lossless, arithmetic) are not walked: their
check is the end-of-image marker alone.

Units: an MCU of an interleaved scan holds ``H x V`` blocks of each of its
components (the sampling factors); a scan of one component has one block per
MCU, over that component's own block grid.
"""

from __future__ import annotations

import numba
import numpy as np

#: JPEG start-of-frame markers: C0-CF except DHT (C4), JPG (C8) and DAC (CC).
SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
#: Frame types walked here: baseline and extended sequential Huffman.
SEQUENTIAL_SOF = (0xC0, 0xC1)
#: Markers without a length field: TEM and the restart markers.
STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})
EOI, SOS = 0xD9, 0xDA
_DHT, _DRI = 0xC4, 0xDD
#: Bytes after FF that do not end a scan's data: a stuffed zero and the restart markers.
_IN_SCAN = frozenset({0x00, *range(0xD0, 0xD8)})


#: Codes of up to this many bits decode by one table lookup.
FAST_BITS = 12


@numba.njit(cache=True, nogil=True)
def install_table(counts, symbols, table, fast):  # pragma: no cover - compiled
    """Fill the decoding tables of one DHT table (annex F.2.2.3, canonical codes).

    counts: (16,) codes of each length 1..16; symbols: (sum(counts),) their
    values in the table's order. table: (2, 17) int32, set so that column L
    (1..16) of row 0 is the largest code of length L (-1 if none) and a code c
    of length L is ``symbols[c + table[1, L]]``. fast: (2 ** FAST_BITS,) int32,
    set so that each FAST_BITS-bit prefix maps to ``length << 8 | symbol`` of
    the code it starts with, or 0 where that code is longer.
    """
    table[:] = -1
    fast[:] = 0
    code = index = 0
    for length in range(1, 17):
        n = np.int64(counts[length - 1])
        if n:
            table[1, length] = index - code
            table[0, length] = code + n - 1
        for _ in range(n):
            if length <= FAST_BITS:
                lo = code << (FAST_BITS - length)
                fast[lo:lo + (1 << (FAST_BITS - length))] = length << 8 | np.int64(symbols[index])
            code += 1
            index += 1
        code <<= 1


@numba.njit(cache=True, nogil=True, inline="always")
def _fill(data, pos, buf, nbits):  # pragma: no cover - compiled
    """Read bytes into the bit buffer up to 56 bits or the next marker: (pos, buf, nbits)."""
    n = len(data)
    while nbits <= 48 and pos < n:
        byte = np.int64(data[pos])
        if byte == 0xFF:
            if pos + 1 >= n or data[pos + 1] != 0:
                break  # a marker: the segment's data ends here
            pos += 1
        pos += 1
        buf = ((buf << 8) | byte) & ((1 << (nbits + 8)) - 1)
        nbits += 8
    return pos, buf, nbits


@numba.njit(cache=True, nogil=True, inline="always")
def _symbol(buf, nbits, t, tables, fast, values):  # pragma: no cover - compiled
    """(symbol, bits it used) of the next code of table ``t`` in the buffer; symbol -1 when the bits run out first or
    no code of 16 bits or less matches."""
    if nbits >= FAST_BITS:
        entry = np.int64(fast[t, (buf >> (nbits - FAST_BITS)) & ((1 << FAST_BITS) - 1)])
        if entry:
            return entry & 255, entry >> 8
    for length in range(1, 17):
        if length > nbits:
            return -1, 0
        code = (buf >> (nbits - length)) & ((1 << length) - 1)
        if code <= tables[t, 0, length]:
            return np.int64(values[t, code + tables[t, 1, length]]), length
    return -1, 0


@numba.njit(cache=True, nogil=True)
def _walk(data, start, tables, fast, values, dc_of, ac_of, n_mcus, interval):  # pragma: no cover - compiled
    """(MCUs coded, offset where the data stopped) of one scan whose entropy-coded data starts at ``start``.

    tables: (8, 2, 17) and fast: (8, 2 ** FAST_BITS) int32 (``install_table``;
    DC tables 0..3, AC 4..7); values: (8, 256) uint8
    symbols; dc_of, ac_of: (B,) the table of each block of one MCU;
    interval: MCUs between restart markers (0: none).
    """
    pos, buf, nbits = start, 0, 0
    for mcu in range(n_mcus):
        if interval > 0 and mcu > 0 and mcu % interval == 0:  # a restart marker, byte-aligned
            buf, nbits = 0, 0
            if pos + 1 >= len(data) or data[pos] != 0xFF or not 0xD0 <= data[pos + 1] <= 0xD7:
                return mcu, pos
            pos += 2
        for b in range(len(dc_of)):
            k, t = 0, dc_of[b]
            while k < 64:  # k: the coefficient the next symbol codes (0: DC)
                if nbits < 32:
                    pos, buf, nbits = _fill(data, pos, buf, nbits)
                symbol, used = _symbol(buf, nbits, t, tables, fast, values)
                size = symbol if k == 0 else symbol & 15
                if symbol < 0 or used + size > nbits:
                    return mcu, pos
                nbits -= used + size  # the code, then the magnitude's bits
                if k == 0:
                    k, t = 1, ac_of[b]
                elif symbol == 0:  # end of block
                    break
                else:
                    k += (symbol >> 4) + 1
    return n_mcus, pos


def _segments(data: bytes):
    """(marker, offset of the segment's payload, payload length) of each marker segment, and the scans' data.

    A start-of-scan segment is followed by its entropy-coded data, skipped up
    to the next marker that is neither a stuffed byte nor a restart marker.
    """
    i, n = 2, len(data)
    while i + 1 < n:
        if data[i] != 0xFF:
            return
        marker = data[i + 1]
        if marker == 0xFF or marker in STANDALONE_MARKERS:
            i += 1 if marker == 0xFF else 2
            continue
        if marker == EOI or i + 4 > n:
            return
        length = int.from_bytes(data[i + 2:i + 4], "big")
        yield marker, i + 4, length - 2
        i += 2 + length
        while marker == SOS and i + 1 < n and not (data[i] == 0xFF and data[i + 1] not in _IN_SCAN):
            i = data.find(b"\xff", i + 1)
            i = n if i < 0 else i


def _frame(payload: bytes) -> tuple[int, int, dict[int, tuple[int, int]]]:
    """(width, height, {component id: (H, V)}) of a start-of-frame payload."""
    height, width = int.from_bytes(payload[1:3], "big"), int.from_bytes(payload[3:5], "big")
    comps = {payload[6 + 3 * c]: (payload[7 + 3 * c] >> 4, payload[7 + 3 * c] & 15) for c in range(payload[5])}
    return width, height, comps


def _ceil(a: int, b: int) -> int:
    return -(-a // b)


def _scan_layout(payload: bytes, width: int, height: int, comps: dict[int, tuple[int, int]]):
    """(dc_of, ac_of, MCUs) of a start-of-scan payload: each block's DC and AC table, and the MCU count."""
    hmax = max(h for h, _ in comps.values())
    vmax = max(v for _, v in comps.values())
    ns = payload[0]
    dc_of, ac_of = [], []
    for c in range(ns):
        cid, tables = payload[1 + 2 * c], payload[2 + 2 * c]
        h, v = comps[cid] if ns > 1 else (1, 1)
        dc_of += [tables >> 4] * (h * v)
        ac_of += [4 + (tables & 15)] * (h * v)
    if ns > 1:
        mcus = _ceil(width, 8 * hmax) * _ceil(height, 8 * vmax)
    else:  # the component's own grid: ceil(X * H / Hmax) samples a line, 8 a block
        h, v = comps[payload[1]]
        mcus = _ceil(_ceil(width * h, hmax), 8) * _ceil(_ceil(height * v, vmax), 8)
    return np.array(dc_of, np.int64), np.array(ac_of, np.int64), mcus


def scan_completeness(data: bytes) -> tuple[int, int] | None:
    """(MCUs coded, MCUs promised) summed over the scans of a sequential Huffman JPEG; None for other JPEGs.

    data: the whole file. The counts are equal for a complete file; a file
    cut inside a scan (whatever follows the cut) codes fewer.
    """
    tables = np.full((8, 2, 17), -1, np.int32)
    fast = np.zeros((8, 1 << FAST_BITS), np.int32)
    values = np.zeros((8, 256), np.uint8)
    arr = np.frombuffer(data, np.uint8)
    frame, interval, coded, promised = None, 0, 0, 0
    for marker, at, length in _segments(data):
        payload = data[at:at + length]
        if marker in SEQUENTIAL_SOF:
            frame = _frame(payload)
        elif marker in SOF_MARKERS:
            return None  # progressive, lossless or arithmetic: not walked
        elif marker == _DHT:
            _read_tables(payload, tables, fast, values)
        elif marker == _DRI:
            interval = int.from_bytes(payload[:2], "big")
        elif marker == SOS and frame is not None:
            dc_of, ac_of, mcus = _scan_layout(payload, *frame)
            done, _ = _walk(arr, at + length, tables, fast, values, dc_of, ac_of, mcus, interval)
            coded, promised = coded + done, promised + mcus
    return (coded, promised) if frame is not None else None


def _read_tables(payload: bytes, tables: np.ndarray, fast: np.ndarray, values: np.ndarray) -> None:
    """Install the Huffman tables of a DHT payload into ``tables``, ``fast`` and ``values`` (DC 0..3, AC 4..7)."""
    i = 0
    while i + 17 <= len(payload):
        slot = 4 * (payload[i] >> 4) + (payload[i] & 3)
        counts = np.frombuffer(payload[i + 1:i + 17], np.uint8)
        total = int(counts.sum())
        symbols = np.frombuffer(payload[i + 17:i + 17 + total], np.uint8)
        install_table(counts, symbols, tables[slot], fast[slot])
        values[slot] = 0
        values[slot, :len(symbols)] = symbols
        i += 17 + total
