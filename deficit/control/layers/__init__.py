"""Trajectory layers (deficit.control.registry.Layer): a reference clip -> desired joint torques.

    deepmimic    DeepMimicWalkLayer ("deepmimic_walk"): DeepMimic's walk policy, stable PD
    tracking     TrackingLayer ("tracking"): stable PD + balance through the stance legs, any clip;
                 with reference_sampler (the clip at the control rate), balance, placement
    wholebody    WholeBodyLayer ("whole_body"): whole-body inverse dynamics with contact forces
"""
