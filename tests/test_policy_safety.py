"""Policy checkpoints are loaded without running anything in them (issue 13, "Security").

Every hostile file here is made by the test: a real shipped checkpoint with one payload field
added (what a crafted .pt that still looks like a working policy would be), a bare pickle, an
object array inside the network weights. Each payload would create a marker file when unpickled
unsafely; the tests check that deficit refuses the file with one line naming it, that the marker
was not created, and (so that the test can fail) that an unsafe load of the same file does
create it.
"""
import os
import pickle

import numpy as np
import pytest
import torch

from deficit.control.policy import (
    FORMAT_VERSION,
    PolicyError,
    builtin_policy_path,
    load_policy,
    read_checkpoint,
    save_policy,
)

SHIPPED = ("walk", "balance", "jumping_jack")


class _System:
    """Unpickled unsafely: os.system("touch MARKER")."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


class _Open:
    """Unpickled unsafely: open(MARKER, "w") creates the file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _payload_checkpoint(path, marker, kind):
    ck = read_checkpoint(builtin_policy_path("balance"))
    if kind == "system_field":  # a real checkpoint plus one extra field
        ck["training"]["note"] = _System(marker)
        torch.save(ck, path)
    elif kind == "open_field":
        ck["payload"] = _Open(marker)
        torch.save(ck, path)
    elif kind == "object_array":  # hidden in the network weights, as a numpy object array
        ck["alternates"]["network"]["state_dict"]["0"]["W"] = np.array([_System(marker)], dtype=object)
        torch.save(ck, path)
    elif kind == "legacy_torch_format":
        ck["payload"] = _System(marker)
        torch.save(ck, path, _use_new_zipfile_serialization=False)
    elif kind == "bare_pickle":
        path.write_bytes(pickle.dumps({"format_version": FORMAT_VERSION, "x": _System(marker)}, protocol=2))
    else:
        raise AssertionError(kind)
    return path


KINDS = ("system_field", "open_field", "object_array", "legacy_torch_format", "bare_pickle")


@pytest.mark.parametrize("kind", KINDS)
def test_hostile_checkpoint_is_refused_and_runs_nothing(tmp_path, kind):
    marker = tmp_path / "PWNED"
    path = _payload_checkpoint(tmp_path / f"{kind}.pt", marker, kind)
    with pytest.raises(PolicyError) as ei:
        read_checkpoint(path)
    msg = str(ei.value)
    assert str(path) in msg and "refused" in msg and "\n" not in msg, msg
    assert not marker.exists(), "loading the checkpoint ran its payload"
    # the payload is real: an unsafe load runs it (so this test fails if deficit loaded unsafely)
    try:
        torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # noqa: BLE001 (a bare pickle is no torch file; its payload ran before that)
        pass
    assert marker.exists()


@pytest.mark.parametrize("kind", ["system_field", "bare_pickle"])
def test_hostile_checkpoint_refused_by_run_and_policy_info(character, tmp_path, kind):
    """The ways a checkpoint reaches deficit: load_policy (run/sweep --policy, a config's policy:)
    and `deficit policy info`; both refuse, exit 2, and run nothing."""
    from typer.testing import CliRunner

    from deficit.cli import app

    marker = tmp_path / "PWNED"
    path = _payload_checkpoint(tmp_path / "evil.pt", marker, kind)
    with pytest.raises(PolicyError, match="refused"):
        load_policy(str(path), "balance", character)
    r = CliRunner().invoke(app, ["policy", "info", str(path), "--json"])
    assert r.exit_code == 2, r.output
    assert "refused" in r.output and "Traceback" not in r.output
    assert not marker.exists()


@pytest.mark.parametrize("motion", SHIPPED)
def test_shipped_checkpoints_are_plain_data(motion):
    """The packaged policies load with torch's weights_only and no allow-list at all: only dicts,
    lists, str, numbers and tensors (format 2)."""
    path = builtin_policy_path(motion)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["format_version"] == FORMAT_VERSION == 2

    def walk(o):
        if isinstance(o, dict):
            assert all(isinstance(k, (str, int)) for k in o)
            for v in o.values():
                walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)
        else:
            assert o is None or type(o) in (str, int, float, bool, torch.Tensor), type(o)

    walk(raw)
    # read_checkpoint hands the controllers numpy arrays, as format 1 did
    ck = read_checkpoint(path)
    net = ck["alternates"]["network"]
    assert isinstance(net["config"]["pairs"], np.ndarray) and net["config"]["pairs"].dtype == np.int32
    assert net["state_dict"]["0"]["W"].dtype == np.float32


def test_format_1_checkpoint_still_reads(tmp_path):
    """A format-1 file (numpy arrays, TorchVersion) is read safely with the same values."""
    from torch.torch_version import TorchVersion

    W = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    ck = {"format_version": 1, "character": {"id": "humanoid", "muscle_sha256": "0" * 64},
          "motion": {"id": "balance", "clip_sha256": "1" * 64},
          "rates": {"control_hz": 30.0, "sim_hz": 240.0, "coordinator_hz": 240.0},
          "trajectory_layer": {"kind": "tracking", "config": {}},
          "coordinator": {"kind": "network", "config": {"pairs": np.array([[0, 1], [2, 3]], dtype=np.int32)},
                          "state_dict": {"0": {"W": W, "b": np.ones(3, np.float64)}}},
          "versions": {"torch": TorchVersion("2.13.0")}}
    torch.save(ck, tmp_path / "v1.pt")
    with pytest.raises(Exception):  # without the allow-list torch refuses it (what it needs)
        torch.load(tmp_path / "v1.pt", weights_only=True)
    back = read_checkpoint(tmp_path / "v1.pt")
    assert back["format_version"] == 1 and back["versions"]["torch"] == "2.13.0"
    sd = back["coordinator"]["state_dict"]["0"]
    assert sd["W"].dtype == np.float32 and sd["W"].tobytes() == W.tobytes()
    assert sd["b"].dtype == np.float64 and np.array_equal(sd["b"], np.ones(3))
    assert back["coordinator"]["config"]["pairs"].tolist() == [[0, 1], [2, 3]]


def test_save_policy_writes_plain_data_and_round_trips_bit_exactly(character, tmp_path):
    """save_policy stores numpy weights as tensors; reading back gives the same bytes, and the
    network coordinator rebuilt from the file is the shipped one."""
    shipped = load_policy(None, "balance", character, {"coordinator": "network"})
    base = load_policy(None, "balance", character)
    path = save_policy(tmp_path / "b.pt", base, character, training={"err": np.float64(0.25), "hidden": (4, 5)},
                       alternates={"network": shipped.coordinator})
    raw = torch.load(path, map_location="cpu", weights_only=True)  # no allow-list needed
    assert raw["format_version"] == FORMAT_VERSION
    assert type(raw["training"]["err"]) is float and raw["training"]["hidden"] == [4, 5]
    assert type(raw["versions"]["torch"]) is str
    back = load_policy(str(path), "balance", character, {"coordinator": "network"})
    assert len(back.coordinator.weights) == len(shipped.coordinator.weights)
    for (W0, b0), (W1, b1) in zip(shipped.coordinator.weights, back.coordinator.weights):
        assert W0.tobytes() == W1.tobytes() and b0.tobytes() == b1.tobytes()
    assert back.coordinator.pairs.tobytes() == shipped.coordinator.pairs.tobytes()


@pytest.mark.parametrize("content,match", [
    (b"", "empty"),
    (b"not a torch file", "not a file written by torch.save"),
])
def test_not_a_checkpoint_one_line(tmp_path, content, match):
    p = tmp_path / "x.pt"
    p.write_bytes(content)
    with pytest.raises(PolicyError, match=match) as ei:
        read_checkpoint(p)
    assert str(p) in str(ei.value) and "\n" not in str(ei.value)


def test_truncated_checkpoint_one_line(tmp_path):
    p = tmp_path / "cut.pt"
    p.write_bytes(builtin_policy_path("balance").read_bytes()[:5000])
    with pytest.raises(PolicyError, match="not a deficit policy checkpoint") as ei:
        read_checkpoint(p)
    assert str(p) in str(ei.value) and "\n" not in str(ei.value)


@pytest.mark.parametrize("edit,match", [
    (lambda ck: ck.pop("motion"), r"no motion \{id, clip_sha256\}"),
    (lambda ck: ck.update(format_version="2"), "format_version '2'"),
    (lambda ck: ck.update(format_version=FORMAT_VERSION + 1), "newer"),
    (lambda ck: ck["rates"].update(coordinator_hz=0.0), "rates.coordinator_hz 0.0"),
])
def test_malformed_fields_are_named(tmp_path, edit, match):
    raw = torch.load(builtin_policy_path("balance"), map_location="cpu", weights_only=True)
    edit(raw)
    torch.save(raw, tmp_path / "m.pt")
    with pytest.raises(PolicyError, match=match):
        read_checkpoint(tmp_path / "m.pt")
