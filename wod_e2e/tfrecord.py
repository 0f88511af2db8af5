"""TFRecord shards without TensorFlow: memory-mapped reads with both CRCs checked, atomic writes.

Framing of each record (little endian):
    uint64 length | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)
with masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 mod 2**32. No compression.

A shard is memory-mapped, not read: both CRCs are computed on the mapped pages and a record's payload
is a read-only memoryview of them, so a 2.3 MB frame is never copied into a bytes object (that copy
cost more than parsing the frame). The pages behind the reader are dropped from the process as it
goes, so its memory stays one record whatever the shard's size; a view kept past that point stays
valid (the kernel maps the page again from the page cache). Shards are immutable inputs: a file
truncated while mapped would fault the reader.
"""

from __future__ import annotations

import mmap
import os
import struct
import warnings
from typing import Callable, Iterable, Iterator

import crc32c
import numpy as np

from common.atomic import atomic_file
from common.errors import BadInput

_HEADER = struct.Struct("<QI")  # length, masked crc of the 8 length bytes
_FOOTER = struct.Struct("<I")  # masked crc of the data
FRAMING_BYTES = _HEADER.size + _FOOTER.size  # what a record holds besides its data
_MASK_DELTA = 0xA282EAD8
CORRUPT_RECORD, EMPTY_SHARD = "corrupt record", "empty shard"
_RESYNC_WINDOW = 1 << 22  # bytes searched at a time for the next intact record after a damaged header

if not crc32c.hardware_based:
    warnings.warn("crc32c is running in software: reading shards will be CPU-bound on checksums")


def masked_crc(data) -> int:
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def _corrupt(path, index, offset, detail, lost_bytes=None, lost_records=None) -> BadInput:
    return BadInput(CORRUPT_RECORD, detail, file=str(path), record=index, offset=offset,
                    lost_bytes=lost_bytes, lost_records=lost_records)


class _MappedShard:
    """A shard's bytes, memory-mapped read-only; the mapping lives as long as any view into it."""

    def __init__(self, path: str | os.PathLike):
        self.path = path
        with open(path, "rb") as f:
            empty = os.fstat(f.fileno()).st_size == 0  # mmap refuses an empty file
            self.map = None if empty else mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        self.view = memoryview(self.map if self.map is not None else b"")
        self.size = len(self.view)
        self.released = 0  # the pages before this offset were dropped from the process

    def whole_length(self, offset) -> int | None:
        """The data length of the record at `offset` if its header is whole, its length CRC holds
        and its data and footer fit in the file; None otherwise."""
        header = self.view[offset:offset + _HEADER.size]
        if len(header) < _HEADER.size:
            return None
        length, length_crc = _HEADER.unpack(header)
        if masked_crc(header[:8]) != length_crc or offset + length + FRAMING_BYTES > self.size:
            return None
        return length

    def data_holds(self, offset, length) -> bool:
        start = offset + _HEADER.size
        footer = self.view[start + length:start + length + _FOOTER.size]
        return masked_crc(self.view[start:start + length]) == _FOOTER.unpack(footer)[0]

    def check(self, index, offset, check_data: bool) -> tuple[int | None, BadInput | None, int | None]:
        """(data length, None, _) if a whole record starts at `offset` (and its data CRC holds, with
        `check_data`); else (None, the error, the offset where reading can go on or None)."""
        length = self.whole_length(offset)
        if length is None:
            return None, *self.framing_error(index, offset)
        if check_data and not self.data_holds(offset, length):
            return None, _corrupt(self.path, index, offset, "data CRC mismatch", length + FRAMING_BYTES, 1), \
                offset + length + FRAMING_BYTES
        return length, None, None

    def payload(self, offset, length) -> memoryview:
        return self.view[offset + _HEADER.size:offset + _HEADER.size + length]

    def framing_error(self, index, offset) -> tuple[BadInput, int | None]:
        """Why no whole record starts at `offset`, and where reading can go on (None: nowhere, the
        file ends in this record). Every byte up to that point is lost, and said so."""
        header = self.view[offset:offset + _HEADER.size]
        lost = self.size - offset
        if len(header) < _HEADER.size:
            return _corrupt(self.path, index, offset, f"truncated header ({len(header)} of {_HEADER.size} bytes; "
                            f"the file ends here)", lost, 1), None
        length, length_crc = _HEADER.unpack(header)
        if masked_crc(header[:8]) == length_crc:  # a whole header whose record runs past the end
            return _corrupt(self.path, index, offset, f"truncated data ({lost - _HEADER.size} of "
                            f"{length + _FOOTER.size} bytes; the file ends here)", lost, 1), None
        resume = self.next_record(offset)
        # Exactly one record was lost if the bytes up to `resume` are one record whose header alone is damaged.
        one = resume - offset >= FRAMING_BYTES and self.data_holds(offset, resume - offset - FRAMING_BYTES)
        ends = f"byte {resume}, where the next intact record starts" if resume < self.size else "the end of the file"
        detail = (f"length CRC mismatch: {resume - offset} bytes unreadable up to {ends}; "
                  f"{'1 record' if one else 'at least 1 record'} lost")
        return _corrupt(self.path, index, offset, detail, resume - offset, 1 if one else None), \
            (resume if resume < self.size else None)

    def next_record(self, offset) -> int:
        """The first offset after `offset` where a whole record starts with both CRCs holding, or
        the file's size if there is none.

        A candidate's length must fit in the file, so its high bytes are zero: numpy finds those
        offsets a window at a time, and only they are checked with the CRCs."""
        zero_high = 8 - (self.size.bit_length() + 7) // 8  # bytes 8 - zero_high .. 7 of a fitting length
        data = np.frombuffer(self.view, np.uint8)
        start = offset + 1
        while start + FRAMING_BYTES <= self.size:
            stop = min(start + _RESYNC_WINDOW, self.size - FRAMING_BYTES + 1)  # candidates in [start, stop)
            zero = data[start:stop + 7] == 0
            fits = np.ones(stop - start, bool)
            for byte in range(8 - zero_high, 8):
                fits &= zero[byte:byte + stop - start]
            for candidate in (np.flatnonzero(fits) + start).tolist():
                length = self.whole_length(candidate)
                if length is not None and self.data_holds(candidate, length):
                    return candidate
            start = stop
        return self.size

    def release_before(self, offset: int) -> None:
        """Drop the whole pages before `offset` from this process (they stay in the page cache)."""
        end = offset - offset % mmap.PAGESIZE
        if self.map is not None and end > self.released:
            self.map.madvise(mmap.MADV_DONTNEED, self.released, end - self.released)
            self.released = end


def _walk(shard: _MappedShard, offset: int, index: int, count: int | None, check_data: bool,
          on_bad: Callable[[BadInput], None] | None) -> Iterator[tuple[int, int, int]]:
    """(index, offset, length) of each record from `offset`, resyncing after a damaged one.

    A damaged record raises, or with `on_bad` is passed to it: a bad data CRC (checked only with
    `check_data`) loses that record; a bad length CRC loses the bytes up to the next offset where a
    whole record starts with both CRCs holding (one record, or more if several headers are damaged:
    the error says which); a truncated tail loses the rest of the file. Records after a loss are
    numbered as if it was one record."""
    end_index = None if count is None else index + count
    while offset < shard.size and (end_index is None or index < end_index):
        length, error, resume = shard.check(index, offset, check_data)
        if error is None:
            yield index, offset, length
            shard.release_before(offset)
            offset, index = offset + length + FRAMING_BYTES, index + 1
            continue
        if on_bad is None:
            raise error
        on_bad(error)
        if resume is None:
            return
        offset, index = resume, index + 1


def read_records(path: str | os.PathLike,
                 on_bad: Callable[[BadInput], None] | None = None, *,
                 start_offset: int = 0, start_index: int = 0,
                 count: int | None = None) -> Iterator[tuple[int, memoryview]]:
    """Yield `(byte_offset, payload)` for the records of a shard, in file order; the payload is a
    read-only memoryview into the mapped shard (`bytes(payload)` copies it).

    Raises `BadInput` (reason "corrupt record") naming the file, record index and byte offset on a
    CRC mismatch or a truncated tail; with `on_bad`, passes it there instead and reads on after the
    damage (see `_walk`). `start_offset`/`start_index` (a record boundary from `index_records` and
    its index) and `count` read a contiguous run of records, so that workers can split a shard.
    """
    shard = _MappedShard(path)
    for _, offset, length in _walk(shard, start_offset, start_index, count, True, on_bad):
        yield offset, shard.payload(offset, length)


def index_records(path: str | os.PathLike,
                  on_bad: Callable[[BadInput], None] | None = None) -> Iterator[tuple[int, int, int]]:
    """Yield `(index, byte_offset, length)` of every record from the headers alone.

    Data CRCs are checked later, when the records are read; a bad length CRC or a truncated tail
    raises here as in `read_records`, after the records before it have been yielded, or with
    `on_bad` is passed there and indexing goes on after the damage.
    """
    yield from _walk(_MappedShard(path), 0, 0, None, False, on_bad)


def empty_shard_error(path: str | os.PathLike) -> BadInput:
    """A 0-byte shard: a valid TFRecord file of no records, but never what a WOD-E2E writer meant."""
    return BadInput(EMPTY_SHARD, "the file is empty (0 bytes): no records", file=str(path), offset=0, lost_bytes=0)


def read_record_at(path: str | os.PathLike, offset: int, index: int | None = None) -> memoryview:
    """The payload of the one record that starts at `offset`, both CRCs checked; only that record's
    pages are read, however large the shard."""
    shard = _MappedShard(path)
    if offset >= shard.size:
        raise _corrupt(path, index, offset, "no record at this offset (end of file)")
    length, error, _ = shard.check(index, offset, check_data=True)
    if error is not None:
        raise error
    return shard.payload(offset, length)


def encode_record(payload: bytes) -> bytes:
    length = struct.pack("<Q", len(payload))
    return length + struct.pack("<I", masked_crc(length)) + payload + struct.pack("<I", masked_crc(payload))


def write_records(path: str | os.PathLike, payloads: Iterable[bytes]) -> int:
    """Write a shard atomically (temporary name, then rename); returns the number of records."""
    count = 0
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        for payload in payloads:
            f.write(encode_record(payload))
            count += 1
        f.flush()
        os.fsync(f.fileno())
    return count
