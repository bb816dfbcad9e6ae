"""Episodes compute what they computed when the snapshot was recorded, bit for bit.

The snapshot (tests/snapshots/episodes.json, written by `python tests/behaviour_snapshot.py --write`
on the code before a behaviour-preserving change) holds the outcome fields and the sha256 of the
activation traces of walk, balance and jumping-jack episodes (full strength and weakened) and one
Lee 2019 (MASS) walk. Floating-point results are exact on one machine kind; a new processor kind
may differ in the last bits (numba compiles for the host), so this runs in the slow tier
(`make test-slow`) and is rerun, and re-recorded deliberately, around refactorings.
"""
import pytest

from behaviour_snapshot import EPISODES, MASS_REF, compare


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(EPISODES))
def test_episode_matches_snapshot(name):
    if EPISODES[name].get("model") == "mass" and not MASS_REF.is_dir():
        pytest.skip("shared/reference/mass not present")
    diffs = compare([name])
    assert not diffs, "\n".join(diffs)
