"""Muscle coordinators (deficit.control.registry.Coordinator): desired torques -> activations.

    static_optimization   StaticOptimization ("static_optimization"): exact bounded least squares
    network               NetworkCoordinator ("network"): a trained network (deficit.control.train)
    solvers               the compiled active-set and projected-Newton solvers
"""
