import pytest

from synth.config import REPO_RECIPES, ConfigError, load_recipe, merge, parse_overrides

DEFAULTS = {"a": 1, "b": {"c": 2.0, "d": [1, 2]}, "free": {"__open__": True}}


def test_merge_and_overrides():
    conf = merge(DEFAULTS, parse_overrides(["b.c=3.5", "a=7", "b.d=[3]", "free.x=y"]))
    assert conf == {"a": 7, "b": {"c": 3.5, "d": [3]}, "free": {"x": "y"}}
    assert DEFAULTS["b"]["c"] == 2.0  # defaults untouched


def test_unknown_key_lists_valid_ones():
    with pytest.raises(ConfigError) as e:
        merge(DEFAULTS, {"b": {"e": 1}})
    assert "'b.e'" in str(e.value) and "b.c" in str(e.value) and "b.d" in str(e.value)


@pytest.mark.parametrize("bad", ["novalue", "=3", "a..b=1"])
def test_malformed_overrides(bad):
    with pytest.raises(ConfigError):
        parse_overrides([bad])


def test_recipe_extends(tmp_path):
    (tmp_path / "base.yaml").write_text("a: 1\nb: {c: 2}\n")
    (tmp_path / "child.yaml").write_text("extends: base\nb: {c: 3}\n")
    assert load_recipe(tmp_path / "child.yaml") == {"a": 1, "b": {"c": 3}}
    with pytest.raises(ConfigError, match="not found"):
        load_recipe(tmp_path / "nope.yaml")


def test_a_renamed_section_replaces_its_defaults():
    defaults = {"matcher": {"__open__": True, "name": "lightglue"}}
    recipe = {"matcher": {"name": "lightglue", "depth_confidence": -1}}
    from synth.config import deep_update

    stacked = deep_update(recipe, {"matcher": {"name": "omniglue", "size": "paper"}})
    assert stacked == {"matcher": {"name": "omniglue", "size": "paper"}}
    assert merge(defaults, stacked)["matcher"] == {"name": "omniglue", "size": "paper"}
    assert merge({"x": {"name": "a", "k": 1}}, {"x": {"name": "b", "j": 2}}) == {
        "x": {"name": "b", "j": 2}
    }


@pytest.mark.parametrize("path", sorted(REPO_RECIPES.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_recipe_builds(path):
    """A shipped recipe loads under its command's keys and value checks (a typo in a key or a
    value out of range fails here, not hours into a run). ``pretrain_*`` are ``adapt pretrain``'s;
    the others are ``adapt finetune`` / ``eval`` / ``sweep``'s."""
    from adapt.pretrain import build_pretrain_config
    from adapt.recipe import build_config

    build = build_pretrain_config if path.stem.startswith("pretrain") else build_config
    conf = build(path.stem)
    assert conf["train"]["steps"] > 0
