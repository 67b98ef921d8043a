"""Placeholder: Cylinders is being written (see the issues)."""

from ._base import AbstractMethod, register


@register("cylinders")
class Cylinders(AbstractMethod):
    def kernel(self, o, d, tmin, tmax, points, radii):
        raise NotImplementedError("Cylinders is not implemented yet")
