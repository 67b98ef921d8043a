"""Placeholder: Linearized is being written (see the issues)."""

from ._base import AbstractMethod, register


@register("linearized")
class Linearized(AbstractMethod):
    def kernel(self, o, d, tmin, tmax, points, radii):
        raise NotImplementedError("Linearized is not implemented yet")
