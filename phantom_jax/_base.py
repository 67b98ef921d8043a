"""The abstract base of every intersection method, and the name registry.

A method is an equinox Module whose fields are its settings (all static: they size loops or
pick code paths). Its `kernel` intersects ONE ray with ONE curve:

    kernel(o (3,), d (3,), tmin (), tmax (), points (4, 3), radii (4,)) -> Hit

and may override `batch_kernel`, the same on a whole batch (batch axis last), to schedule
work across lanes.

The kernel may assume the pair passed `_geometry.check_pair` (finite, non-degenerate input):
`intersect` checks every pair first and hands bad pairs a stand-in that misses.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax

from ._types import Hit

_REGISTRY: dict[str, type] = {}


_VARIANTS: dict[str, str] = {}  # a variant's name -> the method it is a mode of


def register(name: str, *, variant_of: str | None = None):
    """Class decorator: make a method available as `pj.intersect(..., method=name)`.

    `variant_of` names the method this one is a mode of (the certified phantom is
    `Phantom(certified=True)`): it is intersectable by name like any method, but the
    default method list (`available_methods()`) leaves it out, so loops over "every
    method" (comparisons, figures, the API tests) run each algorithm once.
    """

    def deco(cls):
        cls.name = name
        _REGISTRY[name] = cls
        if variant_of is not None:
            _VARIANTS[name] = variant_of
        return cls

    return deco


class AbstractMethod(eqx.Module):
    """Base class of the intersectors. Subclasses set their settings as static fields.

    `wide_vectors` (a class attribute, not a setting): the eager `pj.intersect` and
    `pj.trace` may compile this method's kernel with `pj.compiler_options()` (512-bit
    vectors on CPU, `_xla`), because its answers are bit for bit the same with them
    (tests/test_api.py checks it). False (the default) for a method whose outputs move
    by an ulp there (CPA in float32, cylinders in float64): its eager answer then stays
    bit-identical to its answer under the caller's `jax.jit`.
    """

    wide_vectors = False

    @abc.abstractmethod
    def kernel(self, o, d, tmin, tmax, points, radii) -> Hit:
        """Intersect one ray with one curve. See the module docstring."""
        raise NotImplementedError

    def batch_kernel(self, o, d, tmin, tmax, points, radii) -> Hit:
        """Intersect a batch laid out batch-minor: `o` is `(3, B)`, `points` `(4, 3, B)`,
        `tmin` `(B,)`, and the Hit's fields carry the batch last too.

        The default is `vmap(kernel)` over the last axis. Iterative methods override it to
        schedule work across the batch (a vmapped while loop runs until its slowest lane).
        """
        return jax.vmap(self.kernel, in_axes=-1, out_axes=-1)(o, d, tmin, tmax, points, radii)

    @property
    def normal_mode(self) -> str:
        """The swept-circle normal this method's `make_hit` calls use (its `normal` field,
        else "exact"): `pj.intersect` attaches the normal's derivative with the same mode."""
        return getattr(self, "normal", "exact")


def resolve_method(method, options: dict) -> AbstractMethod:
    """A method object from a name plus keyword options, or an object plus overrides."""
    if isinstance(method, str):
        try:
            cls = _REGISTRY[method]
        except KeyError:
            raise ValueError(
                f"unknown method {method!r}; available: {', '.join(sorted(_REGISTRY))}"
            ) from None
        try:
            return cls(**options)
        except TypeError as e:
            raise ValueError(f"bad options for method {method!r}: {e}") from None
    if isinstance(method, AbstractMethod):
        if options:
            import dataclasses

            try:
                return dataclasses.replace(method, **options)
            except TypeError as e:
                raise ValueError(f"bad options for {type(method).__name__}: {e}") from None
        return method
    raise ValueError(
        f"method must be a name ({', '.join(sorted(_REGISTRY))}) or a method object such as "
        f"pj.Phantom(); got {method!r}"
    )


def available_methods(variants: bool = False) -> list[str]:
    """The registered method names, sorted: the one list of methods. `variants=True` also
    lists the modes registered with `variant_of` (e.g. "certified")."""
    return sorted(k for k in _REGISTRY if variants or k not in _VARIANTS)
