"""The checks the recipes' option dataclasses share: a ValueError that names the flag (``--batch-size``).

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Args:
    ...     steps: int = 10
    ...     def __post_init__(self):
    ...         check_options(self, at_least_one=("steps",))
"""

from __future__ import annotations

import dataclasses
import json

_ABSENT = object()


def flag(name: str) -> str:
    """The command-line spelling of option ``name`` (``batch_size`` -> ``--batch-size``)."""
    return "--" + name.replace("_", "-")


def check_options(options, at_least_one: tuple[str, ...] = (), positive: tuple[str, ...] = (),
                  non_empty: tuple[str, ...] = (), seeds: tuple[str, ...] = ()) -> None:
    """Raise ValueError naming the first option of ``options`` that is out of range.

    Args:
        options: the dataclass (any object with the named attributes).
        at_least_one: integer options that must be >= 1 (counts, sizes, steps).
        positive: real options that must be > 0 (learning rates).
        non_empty: list options that need at least one value (data set directories).
        seeds: options that must be integers >= 0 (seeds, first episode seeds).
    """
    for name in at_least_one:
        if getattr(options, name) < 1:
            raise ValueError(f"{flag(name)} must be >= 1, got {getattr(options, name)}")
    for name in positive:
        if not getattr(options, name) > 0:
            raise ValueError(f"{flag(name)} must be > 0, got {getattr(options, name)}")
    for name in non_empty:
        if not getattr(options, name):
            raise ValueError(f"{flag(name)} needs at least one value")
    for name in seeds:
        value = getattr(options, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{flag(name)} must be an integer >= 0, got {value!r}")


def parse_preset(text: str, config_class: type, convert: type, what: str) -> tuple[str, dict]:
    """``NAME[,FIELD=VALUE...]`` -> ``(NAME, {FIELD: VALUE})``: how a named preset of a config dataclass with
    fields replaced is written on a command line (a benchmark method's ``@budget`` and ``:objective``).

    Args:
        text: the written setting.
        config_class: the dataclass whose fields may be replaced.
        convert: ``float`` or ``int``, the type of every such field.
        what: the setting's name in the errors (``objective``).

    Example:
        >>> from cstwm_torchrl.planning.cem import PlannerBudget
        >>> parse_preset("cpu,horizon=6", PlannerBudget, int, "budget")
        ('cpu', {'horizon': 6})
    """
    name, *assignments = text.split(",")
    kind = "a number" if convert is float else "an integer"
    return name, _assignments(assignments, config_class, convert, f"{what} {text!r}", kind)


def _assignments(items: list[str], config_class: type, convert, where: str, kind: str) -> dict:
    """``FIELD=VALUE`` items -> ``{FIELD: convert(VALUE)}`` with each FIELD a field of ``config_class``; a bad item
    raises ``ValueError`` starting with ``where`` (and ``kind``: what a value must be)."""
    fields = config_class.__dataclass_fields__
    values = {}
    for item in items:
        field, equals, value = item.partition("=")
        if not equals or field not in fields:
            raise ValueError(f"{where}: {item!r} is not FIELD=VALUE with a field of "
                             f"{config_class.__name__} ({', '.join(fields)})")
        try:
            values[field] = convert(value)
        except ValueError:
            raise ValueError(f"{where}: {field} must be {kind}, got {value!r}") from None
    return values


def parse_overrides(items: list[str], config_class: type) -> dict:
    """``FIELD=JSON_VALUE`` items (a recipe's repeatable ``--set``) -> ``{FIELD: value}``, each FIELD a field of
    the dataclass ``config_class``; anything else raises ``ValueError`` naming the item and the fields.

    Example:
        >>> from cstwm_torchrl.world_model.transition import TransitionConfig
        >>> parse_overrides(["depth=6", 'timestep_spacing="trailing"'], TransitionConfig)
        {'depth': 6, 'timestep_spacing': 'trailing'}
    """
    return _assignments(items, config_class, json.loads, "--set", "a JSON value")


def field_defaults(config_class) -> dict:
    """The JSON values of a dataclass's field defaults (fields without one are left out): what a field
    that a record lacks stands for in :func:`differences`.

    Example:
        >>> from cstwm_torchrl.world_model.transition import TransitionConfig
        >>> field_defaults(TransitionConfig)["timestep_spacing"]
        'leading'
    """
    return json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(config_class)
                                  if f.default is not dataclasses.MISSING}, default=str))


def differences(old, new, prefix: str = "", defaults=_ABSENT) -> list[str]:
    """``"name: old -> new"`` for every field where the JSON values ``old`` and ``new`` differ: how a
    resume names the settings that make it refuse (nested dicts by dotted name; a field only one of
    them has shows as ``(absent)``).

    ``defaults`` (the same nesting) names what a field absent from ``old`` stands for: a setting added
    after ``old`` was recorded, whose default keeps what older versions did, is no difference while
    ``new`` has that default.

    Example:
        >>> differences({"lr": 0.001, "set": {"depth": 2}}, {"lr": 0.003, "set": {"depth": 2}})
        ['lr: 0.001 -> 0.003']
        >>> differences({"lr": 0.001}, {"lr": 0.001, "spacing": "leading"}, defaults={"spacing": "leading"})
        []
    """
    if isinstance(old, dict) and isinstance(new, dict):
        default = defaults if isinstance(defaults, dict) else {}
        return [line for key in sorted(set(old) | set(new), key=str)
                for line in differences(old.get(key, _ABSENT), new.get(key, _ABSENT), f"{prefix}{key}.",
                                        default.get(key, _ABSENT))]
    if old is _ABSENT and defaults is not _ABSENT:
        old = defaults
    if old == new:
        return []
    show = lambda v: "(absent)" if v is _ABSENT else json.dumps(v)  # noqa: E731
    return [f"{prefix[:-1]}: {show(old)} -> {show(new)}"]
