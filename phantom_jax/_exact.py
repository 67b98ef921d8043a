"""Placeholder: Exact is being written (see the issues)."""

from ._base import AbstractMethod, register


@register("exact")
class Exact(AbstractMethod):
    def kernel(self, o, d, tmin, tmax, points, radii):
        raise NotImplementedError("Exact is not implemented yet")
