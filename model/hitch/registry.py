"""The catalogue of hitch models: name -> class, and building one by name with options.

The package registers its own models on import (:mod:`model.hitch`); other packages add theirs
under the entry-point group :data:`ENTRY_POINT_GROUP` (each entry point names a
:class:`~model.hitch.base.HitchModel` subclass), loaded by :func:`load_entry_points`.
"""

from __future__ import annotations

from importlib import metadata

from model.hitch.base import HitchModel

__all__ = ["ENTRY_POINT_GROUP", "MODELS", "get_model", "load_entry_points", "register"]

ENTRY_POINT_GROUP = "hitchfit.models"
"""Entry-point group of hitch models from other packages."""

MODELS: dict[str, type[HitchModel]] = {}


def register(cls: type[HitchModel]) -> type[HitchModel]:
    """Add a model class to the catalogue under its :attr:`~HitchModel.name`."""
    MODELS[cls.name] = cls
    return cls


def get_model(name: str, **options) -> HitchModel:
    """An instance of the catalogue's model ``name`` with ``options``.

    Raises
    ------
    KeyError
        With the list of known names.
    ValueError
        An option the model does not take, or a bad option value.
    """
    try:
        cls = MODELS[name]
    except KeyError:
        raise KeyError(f"unknown hitch model {name!r}; known: {', '.join(sorted(MODELS))}") from None
    try:
        return cls(**options)
    except TypeError as exc:
        raise ValueError(f"hitch model {name!r}: {exc}") from None


def load_entry_points() -> list[str]:
    """Register the models other packages declare under :data:`ENTRY_POINT_GROUP`.

    Returns
    -------
    list of str
        A message for each entry point that failed to load or is not a model (the models that
        loaded are in :data:`MODELS`); a broken plug-in must not take the catalogue down.
    """
    problems = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            cls = ep.load()
        except Exception as exc:  # noqa: BLE001 - any failure of foreign code is reported
            problems.append(f"hitch model entry point {ep.name!r} ({ep.value}) failed to load: {exc}")
            continue
        if not (isinstance(cls, type) and issubclass(cls, HitchModel) and cls.name):
            problems.append(f"hitch model entry point {ep.name!r} ({ep.value}) is not a named "
                            "HitchModel subclass")
            continue
        if cls.name in MODELS and MODELS[cls.name] is not cls:
            problems.append(f"hitch model entry point {ep.name!r}: the name {cls.name!r} is taken")
            continue
        register(cls)
    return problems
