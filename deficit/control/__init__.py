"""Controllers: a policy is a trajectory layer (desired joint torques) and a muscle coordinator
(desired torques -> activations).

    registry       the Layer and Coordinator protocols and the one registry of controller kinds:
                   layer_kinds(), coordinator_kinds(), make_layer(kind, ...), make_coordinator(kind, ...)
    layers/        trajectory layers: deepmimic (DeepMimic's walk policy + stable PD), tracking (stable-PD
                   tracking of any clip; its reference_sampler, balance and placement), wholebody
    coordinators/  static_optimization (the default), network (trained), solvers (compiled QP solvers)
    policy         policies as files (checkpoint I/O, the built-in policy of a clip found by content)
    train          training the network coordinator; build_policies rebuilds the shipped checkpoints
    tfckpt         reading DeepMimic's TensorFlow checkpoint without TensorFlow

Adding a controller is one new module (a class following registry.Layer, e.g. subclassing
registry.LayerBase, or registry.Coordinator) and one registration line at the end of
registry.py; the CLI (--layer, --coordinator), experiment options, sweeps and checkpoints then
know it by its kind. Lower stage than sim/: episodes and the torque-only runner use controllers,
never the reverse.
"""
