"""Read TensorFlow "TensorBundle" checkpoints (NAME.index + NAME.data-XXXXX-of-YYYYY) without TensorFlow.

Format (tensorflow/core/util/tensor_bundle):
- NAME.index is a LevelDB-format SSTable. Footer (last 48 bytes): metaindex BlockHandle, index
  BlockHandle (varint offset, varint size each), zero padding to 40 bytes, magic 0xdb4775248b80fb57.
  Every block is followed by a 5-byte trailer: compression type (0 none, 1 snappy) and a masked
  CRC32C. A block holds prefix-compressed entries (varint shared, varint non_shared, varint
  value_len, key suffix, value) followed by uint32 restart offsets and a uint32 restart count.
  The index block maps a separator key to the BlockHandle of each data block.
- Keys are tensor names; the empty key holds a BundleHeaderProto. Every other value is a
  BundleEntryProto: 1 dtype (enum), 2 shape (TensorShapeProto: 2 repeated Dim{1 size}),
  3 shard_id, 4 offset, 5 size, 6 crc32c (fixed32, masked), 7 slices (unsupported here).
- NAME.data-SSSSS-of-NNNNN holds the raw little-endian tensor bytes at (offset, size).
"""
from __future__ import annotations

import glob
import os
import struct
from dataclasses import dataclass

import numpy as np

_MAGIC = 0xDB4775248B80FB57
_FOOTER_LEN = 48
_BLOCK_TRAILER_LEN = 5

# tensorflow/core/framework/types.proto DataType -> numpy dtype (little endian)
_DTYPES = {
    1: np.dtype("<f4"),  # DT_FLOAT
    2: np.dtype("<f8"),  # DT_DOUBLE
    3: np.dtype("<i4"),  # DT_INT32
    4: np.dtype("u1"),  # DT_UINT8
    5: np.dtype("<i2"),  # DT_INT16
    6: np.dtype("i1"),  # DT_INT8
    9: np.dtype("<i8"),  # DT_INT64
    10: np.dtype("?"),  # DT_BOOL
    17: np.dtype("<u2"),  # DT_UINT16
    19: np.dtype("<f2"),  # DT_HALF
    22: np.dtype("<u4"),  # DT_UINT32
    23: np.dtype("<u8"),  # DT_UINT64
}


class CheckpointError(ValueError):
    pass


# ----------------------------------------------------------------------------------------------
# primitives


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result, shift = 0, 0
    while True:
        if pos >= len(buf):
            raise CheckpointError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 70:
            raise CheckpointError("varint too long")


def _crc32c_table() -> list[int]:
    poly = 0x82F63B78
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE: list[int] | None = None


def crc32c(data: bytes, crc: int = 0) -> int:
    """CRC-32C (Castagnoli), pure Python: fine for index blocks and small tensors."""
    global _CRC_TABLE
    if _CRC_TABLE is None:
        _CRC_TABLE = _crc32c_table()
    t = _CRC_TABLE
    c = crc ^ 0xFFFFFFFF
    for b in data:
        c = t[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def unmask_crc(masked: int) -> int:
    rot = (masked - 0xA282EAD8) & 0xFFFFFFFF
    return ((rot >> 17) | (rot << 15)) & 0xFFFFFFFF


def snappy_decompress(buf: bytes) -> bytes:
    """Raw snappy block decompression (the format LevelDB tables use)."""
    n, pos = _varint(buf, 0)
    out = bytearray()
    while pos < len(buf):
        tag = buf[pos]
        pos += 1
        kind = tag & 3
        if kind == 0:  # literal
            ln = tag >> 2
            if ln >= 60:
                nb = ln - 59
                ln = int.from_bytes(buf[pos : pos + nb], "little")
                pos += nb
            ln += 1
            out += buf[pos : pos + ln]
            pos += ln
            continue
        if kind == 1:
            ln = ((tag >> 2) & 7) + 4
            off = ((tag >> 5) << 8) | buf[pos]
            pos += 1
        elif kind == 2:
            ln = (tag >> 2) + 1
            off = int.from_bytes(buf[pos : pos + 2], "little")
            pos += 2
        else:
            ln = (tag >> 2) + 1
            off = int.from_bytes(buf[pos : pos + 4], "little")
            pos += 4
        if off == 0 or off > len(out):
            raise CheckpointError("bad snappy copy offset")
        start = len(out) - off
        for k in range(ln):  # may overlap
            out.append(out[start + k])
    if len(out) != n:
        raise CheckpointError(f"snappy: expected {n} bytes, got {len(out)}")
    return bytes(out)


def _read_block(data: bytes, offset: int, size: int, verify: bool) -> bytes:
    end = offset + size
    if end + _BLOCK_TRAILER_LEN > len(data):
        raise CheckpointError("block beyond end of file")
    block = data[offset:end]
    ctype = data[end]
    if verify:
        (masked,) = struct.unpack_from("<I", data, end + 1)
        if crc32c(data[offset : end + 1]) != unmask_crc(masked):
            raise CheckpointError(f"block at {offset}: CRC mismatch")
    if ctype == 0:
        return block
    if ctype == 1:
        return snappy_decompress(block)
    raise CheckpointError(f"unsupported block compression type {ctype}")


def _block_entries(block: bytes) -> list[tuple[bytes, bytes]]:
    if len(block) < 4:
        raise CheckpointError("block too short")
    (nrestarts,) = struct.unpack_from("<I", block, len(block) - 4)
    limit = len(block) - 4 - 4 * nrestarts
    if limit < 0:
        raise CheckpointError("bad restart count")
    pos, key, out = 0, b"", []
    while pos < limit:
        shared, pos = _varint(block, pos)
        non_shared, pos = _varint(block, pos)
        vlen, pos = _varint(block, pos)
        key = key[:shared] + block[pos : pos + non_shared]
        pos += non_shared
        out.append((key, block[pos : pos + vlen]))
        pos += vlen
    return out


def read_sstable(path: str, verify: bool = True) -> dict[bytes, bytes]:
    """All key/value pairs of a LevelDB-format table file."""
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) < _FOOTER_LEN:
        raise CheckpointError(f"{path}: too short for an SSTable")
    footer = data[-_FOOTER_LEN:]
    (magic,) = struct.unpack_from("<Q", footer, 40)
    if magic != _MAGIC:
        raise CheckpointError(f"{path}: not an SSTable (magic {magic:#x})")
    pos = 0
    _meta_off, pos = _varint(footer, pos)
    _meta_size, pos = _varint(footer, pos)
    idx_off, pos = _varint(footer, pos)
    idx_size, pos = _varint(footer, pos)
    out: dict[bytes, bytes] = {}
    for _sep, handle in _block_entries(_read_block(data, idx_off, idx_size, verify)):
        off, hp = _varint(handle, 0)
        size, _ = _varint(handle, hp)
        for k, v in _block_entries(_read_block(data, off, size, verify)):
            out[k] = v
    return out


# ----------------------------------------------------------------------------------------------
# protobuf (only what BundleEntryProto needs)


def _proto_fields(buf: bytes):
    """Yield (field number, wire type, value) of a serialized message (value: int or bytes)."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        field, wt = key >> 3, key & 7
        if wt == 0:
            v, pos = _varint(buf, pos)
        elif wt == 1:
            v = struct.unpack_from("<Q", buf, pos)[0]
            pos += 8
        elif wt == 2:
            ln, pos = _varint(buf, pos)
            v = buf[pos : pos + ln]
            pos += ln
        elif wt == 5:
            v = struct.unpack_from("<I", buf, pos)[0]
            pos += 4
        else:
            raise CheckpointError(f"unsupported protobuf wire type {wt}")
        yield field, wt, v


@dataclass(frozen=True)
class BundleEntry:
    name: str
    dtype: int
    shape: tuple[int, ...]
    shard_id: int
    offset: int
    size: int
    crc32c_masked: int | None
    has_slices: bool


def parse_bundle_entry(name: str, buf: bytes) -> BundleEntry:
    dtype, shape, shard, offset, size, crc, slices = 0, [], 0, 0, 0, None, False
    for f, _wt, v in _proto_fields(buf):
        if f == 1:
            dtype = v
        elif f == 2:
            for sf, _swt, sv in _proto_fields(v):
                if sf == 2:  # Dim
                    dim = 0
                    for df, _dwt, dv in _proto_fields(sv):
                        if df == 1:
                            dim = dv - (1 << 64) if dv >= 1 << 63 else dv
                    shape.append(dim)
        elif f == 3:
            shard = v
        elif f == 4:
            offset = v
        elif f == 5:
            size = v
        elif f == 6:
            crc = v
        elif f == 7:
            slices = True
    return BundleEntry(name, dtype, tuple(shape), shard, offset, size, crc, slices)


# ----------------------------------------------------------------------------------------------
# public API


class TensorBundle:
    """A TF checkpoint opened read-only. `prefix` is the path without .index (e.g. 'x.ckpt')."""

    def __init__(self, prefix: str, verify_index: bool = True):
        if prefix.endswith(".index"):
            prefix = prefix[: -len(".index")]
        self.prefix = prefix
        index_path = prefix + ".index"
        if not os.path.exists(index_path):
            raise FileNotFoundError(f"{index_path}: no such checkpoint index")
        table = read_sstable(index_path, verify=verify_index)
        self.num_shards = 1
        self.entries: dict[str, BundleEntry] = {}
        for k, v in table.items():
            if k == b"":  # BundleHeaderProto
                for f, _wt, val in _proto_fields(v):
                    if f == 1:
                        self.num_shards = val
                    elif f == 2 and val != 0:
                        raise CheckpointError("big-endian checkpoints are not supported")
                continue
            name = k.decode("utf-8")
            self.entries[name] = parse_bundle_entry(name, v)
        self._shards: dict[int, bytes] = {}

    def names(self) -> list[str]:
        return sorted(self.entries)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {n: e.shape for n, e in sorted(self.entries.items())}

    def _shard(self, shard_id: int) -> bytes:
        if shard_id not in self._shards:
            path = f"{self.prefix}.data-{shard_id:05d}-of-{self.num_shards:05d}"
            if not os.path.exists(path):
                cands = glob.glob(f"{self.prefix}.data-{shard_id:05d}-of-*")
                if not cands:
                    raise FileNotFoundError(f"{path}: checkpoint data shard missing")
                path = cands[0]
            with open(path, "rb") as fh:
                self._shards[shard_id] = fh.read()
        return self._shards[shard_id]

    def tensor(self, name: str, verify: bool = False) -> np.ndarray:
        if name not in self.entries:
            raise KeyError(f"{name!r} not in checkpoint {self.prefix}; have {self.names()}")
        e = self.entries[name]
        if e.has_slices:
            raise CheckpointError(f"{name}: partitioned (sliced) tensors are not supported")
        if e.dtype not in _DTYPES:
            raise CheckpointError(f"{name}: unsupported dtype enum {e.dtype}")
        dt = _DTYPES[e.dtype]
        n = int(np.prod(e.shape)) if e.shape else 1
        if n * dt.itemsize != e.size:
            raise CheckpointError(f"{name}: size {e.size} B does not match shape {e.shape} of {dt}")
        raw = self._shard(e.shard_id)[e.offset : e.offset + e.size]
        if len(raw) != e.size:
            raise CheckpointError(f"{name}: data shard truncated")
        if verify and e.crc32c_masked is not None and crc32c(raw) != unmask_crc(e.crc32c_masked):
            raise CheckpointError(f"{name}: tensor CRC mismatch")
        return np.frombuffer(raw, dtype=dt).reshape(e.shape).astype(dt.newbyteorder("="), copy=True)

    def __contains__(self, name: str) -> bool:
        return name in self.entries

    def __getitem__(self, name: str) -> np.ndarray:
        return self.tensor(name)


def load_checkpoint(prefix: str) -> dict[str, np.ndarray]:
    """Every tensor of a checkpoint as a name -> numpy array dict."""
    b = TensorBundle(prefix)
    return {n: b.tensor(n) for n in b.names()}
