"""Policy checkpoints (issue 4 §1)."""
import numpy as np
import pytest

from deficit.control.policy import FORMAT_VERSION, PolicyError, default_policy, load_policy, read_checkpoint, save_policy


def test_checkpoint_round_trip_and_refusals(character, tmp_path):
    pol = default_policy("walk", character)
    path = save_policy(tmp_path / "walk.pt", pol, character, training={"note": "test"})
    ck = read_checkpoint(path)
    assert ck["format_version"] == FORMAT_VERSION
    assert ck["character"]["muscle_sha256"] == character.muscles.sha256
    assert ck["motion"]["id"] == "walk" and len(ck["motion"]["clip_sha256"]) == 64
    assert ck["trajectory_layer"]["kind"] == "deepmimic_walk"
    assert {"torch", "numpy", "deficit"} <= set(ck["versions"])
    back = load_policy(str(path), "walk", character)
    assert back.layer.name == pol.layer.name and back.coordinator.kind == pol.coordinator.kind
    # another clip: refused, naming both
    with pytest.raises(PolicyError, match="balance"):
        load_policy(str(path), "balance", character)
    # another muscle set: refused
    import torch

    ck["character"]["muscle_sha256"] = "0" * 64
    torch.save(ck, tmp_path / "other.pt")
    with pytest.raises(PolicyError, match="muscle set"):
        load_policy(str(tmp_path / "other.pt"), "walk", character)


def test_not_a_checkpoint(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(PolicyError, match="not a deficit policy checkpoint"):
        read_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        read_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("motion", ["walk", "balance", "jumping_jack"])
def test_shipped_policies_match_the_character_and_clips(character, motion):
    """The packaged checkpoints are the defaults; editing the muscle file or a clip without rebuilding
    them (python -m deficit.control.build_policies) makes this fail."""
    from deficit.control.policy import builtin_policy_path

    path = builtin_policy_path(motion)
    assert path.exists(), path
    pol = load_policy(None, motion, character)
    assert pol.meta.get("checkpoint") == str(path)
    assert pol.coordinator.kind == "static_optimization"
    ck = read_checkpoint(path)
    assert "network" in ck["alternates"] and ck["training"]["realization_error_network"] < 0.2
    net = load_policy(None, motion, character, {"coordinator": "network"}).coordinator
    assert net.kind == "network" and net.weights is not None
