"""deficit: muscle-deficiency experiments on a muscle-actuated simulated human in PyBullet."""

__version__ = "0.1.0"
