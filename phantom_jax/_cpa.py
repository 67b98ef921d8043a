"""Placeholder: CPA is being written (see the issues)."""

from ._base import AbstractMethod, register


@register("cpa")
class CPA(AbstractMethod):
    def kernel(self, o, d, tmin, tmax, points, radii):
        raise NotImplementedError("CPA is not implemented yet")
