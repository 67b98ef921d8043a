"""Placeholder: Phantom is being written."""

from ._base import AbstractMethod, register


@register("phantom")
class Phantom(AbstractMethod):
    def kernel(self, o, d, tmin, tmax, points, radii):
        raise NotImplementedError
