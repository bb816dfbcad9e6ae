"""The muscle model: one home per part of it.

    hill        the Hill-type force curves and their constants (MuscleVAE eq. 25): the only copy
    routing     MuscleLayer: LBS-routed polylines, lengths, moment arms, forces -> joint torques
    kernels     the compiled (numba) per-step evaluation of routing + hill (tests compare them)
    activation  activation dynamics: none, first order (Thelen 2003), 3CC-r fatigue; the registry

Add a muscle model's curve in `hill`, a new activation dynamics in `activation.ACTIVATION_DYNAMICS`.
"""
from .hill import E0, FV_VMAX, KPE, force_length_active, force_length_passive, force_velocity
from .routing import LBS_RADIUS_M, MuscleLayer, MuscleState

__all__ = ["E0", "FV_VMAX", "KPE", "LBS_RADIUS_M", "MuscleLayer", "MuscleState", "force_length_active",
           "force_length_passive", "force_velocity"]
