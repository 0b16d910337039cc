"""The recipe schema: every section a recipe may hold, with its defaults.

A recipe is one YAML file with a section per stage (``render``, later ``features``, ``matcher``,
``train``, ``eval``). Commands merge the whole recipe against this schema, so a typo in any
section is reported with the valid keys, whichever command reads the file.
"""

from __future__ import annotations

from synth.config import Check, check_values, deep_update, load_recipe, merge, parse_overrides


def recipe_schema() -> dict:
    """All sections: ``data``, ``render``, ``features``, ``labels``, ``matcher``, ``train``
    (:func:`adapt.finetune.finetune_schema`), ``eval`` and ``sweep``
    (:func:`adapt.evaluation.run.eval_schema`)."""
    from adapt.evaluation.run import eval_schema

    return eval_schema()


def recipe_checks() -> dict[str, Check]:
    """The value checks of every section (type, range, choices per dotted key), declared beside
    each section's defaults: :func:`adapt.finetune.finetune_checks` and
    :func:`adapt.evaluation.run.eval_checks`."""
    from adapt.evaluation.run import eval_checks

    return eval_checks()


def build_config(recipe: str | None, overrides: list[str] | None = None) -> dict:
    """Defaults < recipe file < ``key=value`` overrides, checked against :func:`recipe_schema`
    (keys) and :func:`recipe_checks` (values)."""
    conf = load_recipe(recipe) if recipe else {}
    conf = deep_update(conf, parse_overrides(overrides or []))
    return check_values(merge(recipe_schema(), conf), recipe_checks())
