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
    from adapt.jobs.pretrain import build_pretrain_config
    from adapt.jobs.recipe import build_config

    build = build_pretrain_config if path.stem.startswith("pretrain") else build_config
    conf = build(path.stem)
    assert conf["train"]["steps"] > 0


# ----------------------------------------------------------------------------- sections
def test_a_value_where_a_section_belongs_names_the_key():
    """``b=null`` or ``b=noise`` would drop every key of section ``b`` (and fail later with a raw
    TypeError): it is refused, naming the dotted key and the keys that can be set."""
    for value in (None, "noise", 3, [1, 2]):
        with pytest.raises(ConfigError) as e:
            merge({"outer": DEFAULTS}, {"outer": {"b": value}})
        msg = str(e.value)
        assert msg.startswith("outer.b=") and "is a section" in msg and "outer.b.c" in msg
    with pytest.raises(ConfigError, match="free=x is not allowed: free is a section"):
        merge(DEFAULTS, {"free": "x"})  # a free-form section needs a mapping too
    assert merge(DEFAULTS, {"b": {}}) == merge(DEFAULTS, {})  # an empty mapping changes nothing


def test_settings_that_are_no_mapping_say_so():
    with pytest.raises(ConfigError) as e:
        merge(DEFAULTS, "noise")  # type: ignore[arg-type]
    assert "<root>" not in str(e.value) and "mapping" in str(e.value) and "b.c" in str(e.value)


# ----------------------------------------------------------------------------- ranges
def test_range_check_accepts_pairs_and_coerces_their_ends():
    from synth.config import Check

    check = Check("range", low=0, high=1)
    assert check.coerce((0.2, "0.3")) == [0.2, 0.3]
    # numbers stay as written (render settings enter cache keys: [0, 1] must not become floats)
    ends = check.coerce([0, 1])
    assert ends == [0, 1] and all(type(v) is int for v in ends)
    assert check.coerce([0.5, 0.5]) == [0.5, 0.5]  # lo == hi: a fixed value
    assert Check("range", of="int").coerce([1, 3.0]) == [1, 3]
    assert Check("range", scalar=True).coerce(30) == 30  # kept a number: read as [30, 30]


@pytest.mark.parametrize(
    "check,value",
    [
        ("pair", 2),  # a number where no number is read as both ends
        ("pair", "0.2,0.3"),
        ("pair", [0.1]),
        ("pair", [0.1, 0.2, 0.3]),
        ("pair", [0.3, 0.2]),  # lo > hi
        ("pair", [-0.1, 0.2]),  # below the bound
        ("pair", [0.1, 1.5]),  # above the bound
        ("pair", ["a", 0.2]),
        ("pair", [True, 0.2]),
        ("pair", [float("nan"), 0.2]),
        ("pair", None),
        ("ints", [1, 2.5]),
        ("scalar", "abc"),
        ("scalar", 91),
    ],
)
def test_range_check_refuses_with_the_key_and_the_form(check, value):
    from synth.config import Check, check_values

    checks = {
        "pair": Check("range", low=0, high=1),
        "ints": Check("range", of="int", low=0),
        "scalar": Check("range", low=-90, high=90, scalar=True),
    }
    with pytest.raises(ConfigError) as e:
        check_values({check: value}, {check: checks[check]}, where="sec.")
    msg = str(e.value)
    assert msg.startswith(f"sec.{check}=") and "a range [lo, hi] of two" in msg
    assert "lo <= hi" in msg and "Fix:" in msg
    assert ("or one number for both ends" in msg) == (check == "scalar")
    assert ("integers, each >= 0" in msg) == (check == "ints")
