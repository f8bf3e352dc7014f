"""Config values are checked at the edge: finite, in range, and files that cannot be configs are refused."""

import dataclasses

import pytest

from glovity.config import bounded, from_mapping, load, load_file
from glovity.errors import ConfigError


@dataclasses.dataclass
class Path_:
    stale_after_s: float = bounded(0.1, 0.001, 1.0, "s")
    ramp_s: float = bounded(1.0, 0.05, 10.0, "s")
    gains: list[float] = dataclasses.field(default_factory=lambda: [1.0, 2.0])
    name: str = "x"


@pytest.mark.parametrize(
    "data, message",
    [
        ({"stale_after_s": 1e9}, "path.stale_after_s: 1000000000.0 is out of range (allowed: 0.001..1 s)"),
        ({"ramp_s": 0}, "path.ramp_s: 0.0 is out of range (allowed: 0.05..10 s)"),
        ({"stale_after_s": float("nan")}, "path.stale_after_s: must be a finite number, got nan"),
        ({"gains": [1, float("inf")]}, "path.gains[1]: must be a finite number, got inf"),
        ({"stale_after_s": 10**400}, "is too large for a number"),
        ({"name": 5}, "path.name: expected a string, got 5"),
        ({"typo": 1}, "unknown config field path.typo"),
    ],
)
def test_a_bad_value_is_refused_naming_the_dotted_field_and_the_allowed_range(data, message):
    with pytest.raises(ConfigError) as exc:
        from_mapping(Path_, data, "path")
    assert message in str(exc.value)
    assert len(str(exc.value)) < 200  # a pathological value cannot flood the message


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("binary.json", b"\xff\xfe\x00", "is not UTF-8 text"),
        ("deep.json", b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        ("deep.toml", b"a = " + b"[" * 5000 + b"]" * 5000, "nested too deeply"),
        ("list.json", b"[1, 2]", "the top level must be a table/object, got list"),
        ("scalar.toml", b"", None),
        ("huge.json", b"1" * 5000, "is not valid JSON"),
        ("broken.toml", b"a = [", "is not valid TOML"),
    ],
)
def test_a_file_that_cannot_be_a_config_is_a_config_error_naming_the_file(tmp_path, name, content, message):
    p = tmp_path / name
    p.write_bytes(content)
    if message is None:
        assert load_file(p) == {}
        return
    with pytest.raises(ConfigError) as exc:
        load_file(p)
    assert message in str(exc.value) and str(p) in str(exc.value)


def test_a_missing_section_is_an_error_unless_it_is_declared_optional(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[hand]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"no \[path\] section \(sections in the file: hand\)"):
        load(Path_, p, section="path")
    assert load(Path_, p, section="path", section_optional=True) == Path_()
