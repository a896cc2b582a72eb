"""Contact control by gradient MPC through the learned model (``docs/method.md``, The gradient MPC).

``mpc``: the model-agnostic optimiser (:class:`~ttnpb.planning.mpc.GradientOptimizer`), the warm start and
input scaling, and :class:`~ttnpb.planning.mpc.MPCPolicy` (the controller as an input policy of the loop).
``tasks``: the paper's three task losses, the smoothing term, E1-E3 and
:func:`~ttnpb.planning.tasks.load_task` for user tasks given by a dotted import path.
Import the submodules (they import torch).
"""
