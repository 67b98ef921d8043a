"""Placeholder: the certified phantom mode is being written (reliability issue)."""


def certified_kernel(method, o, d, tmin, tmax, points, radii):
    raise NotImplementedError("Phantom(certified=True) is being written")
