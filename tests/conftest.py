import numpy as np
import pytest

from deficit.model import load_character
from deficit.skeleton.kinematics import rest_pose

from _helpers import frames


@pytest.fixture(scope="session")
def character():
    return load_character("humanoid")


@pytest.fixture(scope="session")
def layer(character):
    return character.muscle_layer()


@pytest.fixture
def rest_frames(character):
    return frames(character.spec, rest_pose(character.spec))
