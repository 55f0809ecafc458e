"""The ROS-free core: model, costs, solvers, the control policy and its parameters."""


def __getattr__(name: str):
    """``core.deployed_policy``: the policy controller_node runs, built from plain Python
    (``core/controller_params.py``); imported on first use, so a core module stays light."""
    if name == 'deployed_policy':
        from ibvs_ilqg_ros.core.controller_params import deployed_policy

        return deployed_policy
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
