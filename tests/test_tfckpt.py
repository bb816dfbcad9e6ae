"""TensorBundle reader: real pybullet_data checkpoint plus hand-built SSTables."""
import os
import struct

import numpy as np
import pytest

from deficit.control import tfckpt
from deficit.control.layers.deepmimic import default_checkpoint_path


def _have_ckpt():
    return os.path.exists(default_checkpoint_path() + ".index")


pytestmark = pytest.mark.skipif(not _have_ckpt(), reason="pybullet_data policies not installed")


def test_walk_checkpoint_shapes():
    b = tfckpt.TensorBundle(default_checkpoint_path())
    shp = b.shapes()
    assert shp["agent/main/actor/0/dense/kernel"] == (197, 1024)
    assert shp["agent/main/actor/1/dense/kernel"] == (1024, 512)
    assert shp["agent/main/actor/dense/kernel"] == (512, 36)
    assert shp["agent/main/actor/0/dense/bias"] == (1024,)
    assert shp["agent/resource/s_norm/mean"] == (197,)
    assert shp["agent/resource/s_norm/std"] == (197,)
    assert shp["agent/resource/a_norm/mean"] == (36,)
    assert shp["agent/resource/a_norm/std"] == (36,)
    k = b.tensor("agent/main/actor/0/dense/kernel")
    assert k.dtype == np.float32 and np.all(np.isfinite(k)) and np.std(k) > 1e-3


def test_crc_and_known_values():
    b = tfckpt.TensorBundle(default_checkpoint_path())
    # tensor CRCs verify (would raise on a wrong offset/size)
    for n in ["agent/resource/s_norm/mean", "agent/resource/a_norm/std", "agent/main/actor/dense/bias"]:
        b.tensor(n, verify=True)
    # phase is normalized by DeepMimic's fixed offset/scale: mean 0.5, std 0.5
    s_mean = b.tensor("agent/resource/s_norm/mean")
    s_std = b.tensor("agent/resource/s_norm/std")
    assert s_mean[0] == pytest.approx(0.5) and s_std[0] == pytest.approx(0.5)
    # action normalizer = -offset, 1/scale of the env: chest angle std 4.8, axis-z mean 0.2
    a_mean = b.tensor("agent/resource/a_norm/mean")
    a_std = b.tensor("agent/resource/a_norm/std")
    assert a_std[0] == pytest.approx(4.8, rel=1e-5) and a_mean[3] == pytest.approx(0.2, rel=1e-5)
    assert int(b.tensor("agent/resource/s_norm/count")[0]) > 0


def test_corrupted_tensor_detected(tmp_path):
    src = default_checkpoint_path()
    dst = str(tmp_path / "x.ckpt")
    with open(src + ".index", "rb") as f:
        open(dst + ".index", "wb").write(f.read())
    data = bytearray(open(src + ".data-00000-of-00001", "rb").read())
    b = tfckpt.TensorBundle(src)
    e = b.entries["agent/resource/a_norm/std"]
    data[e.offset] ^= 0xFF
    open(dst + ".data-00000-of-00001", "wb").write(bytes(data))
    bad = tfckpt.TensorBundle(dst)
    with pytest.raises(tfckpt.CheckpointError):
        bad.tensor("agent/resource/a_norm/std", verify=True)


def test_not_an_sstable(tmp_path):
    p = tmp_path / "y.ckpt.index"
    p.write_bytes(b"\x00" * 100)
    with pytest.raises(tfckpt.CheckpointError):
        tfckpt.TensorBundle(str(tmp_path / "y.ckpt"))


def _varint(n):
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _block(entries):
    out = bytearray()
    prev = b""
    for k, v in entries:
        shared = 0
        while shared < min(len(prev), len(k)) and prev[shared] == k[shared]:
            shared += 1
        out += _varint(shared) + _varint(len(k) - shared) + _varint(len(v)) + k[shared:] + v
        prev = k
    out += struct.pack("<I", 0) + struct.pack("<I", 1)
    return bytes(out)


def _snappy_literal(raw):  # valid snappy stream made of one literal
    n = len(raw)
    assert n <= 60
    return _varint(n) + bytes([(n - 1) << 2]) + raw


def _mask(crc):
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


@pytest.mark.parametrize("compress", [False, True])
def test_handmade_bundle(tmp_path, compress):
    """A tiny bundle (header + one float tensor) written by hand, raw and snappy-compressed."""
    vals = np.array([[1.5, -2.0, 3.25]], dtype="<f4")
    raw = vals.tobytes()
    shape = b"\x12\x02\x08\x01" + b"\x12\x02\x08\x03"  # dims 1, 3
    entry = b"\x08\x01" + b"\x12" + _varint(len(shape)) + shape + b"\x20\x00" + b"\x28" + _varint(len(raw))
    header = b"\x08\x01"
    data_block = _block([(b"", header), (b"w", entry)])
    payload = _snappy_literal(data_block) if compress else data_block
    ctype = b"\x01" if compress else b"\x00"
    f = bytearray()
    f += payload + ctype + struct.pack("<I", _mask(tfckpt.crc32c(payload + ctype)))
    handle = _varint(0) + _varint(len(payload))
    idx_block = _block([(b"x", handle)])
    idx_off = len(f)
    f += idx_block + b"\x00" + struct.pack("<I", _mask(tfckpt.crc32c(idx_block + b"\x00")))
    meta_off = len(f)
    meta = _block([])
    f += meta + b"\x00" + struct.pack("<I", _mask(tfckpt.crc32c(meta + b"\x00")))
    footer = _varint(meta_off) + _varint(len(meta)) + _varint(idx_off) + _varint(len(idx_block))
    footer += b"\x00" * (40 - len(footer)) + struct.pack("<Q", 0xDB4775248B80FB57)
    f += footer
    prefix = str(tmp_path / "t.ckpt")
    open(prefix + ".index", "wb").write(bytes(f))
    open(prefix + ".data-00000-of-00001", "wb").write(raw)
    b = tfckpt.TensorBundle(prefix)
    assert b.names() == ["w"]
    np.testing.assert_array_equal(b.tensor("w"), vals)
    # a flipped index byte breaks the block CRC
    g = bytearray(f)
    g[3] ^= 0x01
    open(prefix + ".index", "wb").write(bytes(g))
    with pytest.raises(tfckpt.CheckpointError):
        tfckpt.TensorBundle(prefix)


def test_snappy_copy():
    # "abcabcabcabc": literal "abc" + copy(offset 3, len 9) with a 1-byte-offset tag
    stream = _varint(12) + bytes([(3 - 1) << 2]) + b"abc" + bytes([((9 - 4) << 2) | 1, 3])
    assert tfckpt.snappy_decompress(stream) == b"abcabcabcabc"
