"""Small control-affine systems with closed-form barriers, shared by the safety tests."""

from safe_metarl.maths.sets import Ball
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem, HiddenParam


class Wall(ControlAffineSystem):
    """2-D double integrator with a wall ``h = 10 - x - y`` and a 2-norm ball input.

    Written with `safe_metarl.systems.ops`, so it runs on tensors and on DA states.
    """

    name = "wall"
    state_names = ("x", "y", "vx", "vy")
    control_dim = 2
    input_set = Ball()
    barrier_names = ("wall",)
    params = {"u_max": HiddenParam(2.0)}

    def f(self, x, p):
        return ops.stack((x[..., 2], x[..., 3], 0.0, 0.0), dim=-1)

    def g(self, x, p):
        return ops.matrix([[0, 0], [0, 0], [1, 0], [0, 1]], like=x[..., 0])

    def barriers(self, x, p):
        return ops.stack((10.0 - x[..., 0] - x[..., 1],), dim=-1)

    def u_max(self, p):
        return p["u_max"].unsqueeze(-1)
