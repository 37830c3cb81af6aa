"""sewer_jax.config: typed frozen sections, YAML and --set loading, errors, documented defaults."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Callable, Literal

import pytest
import yaml

from sewer_jax import config as config_mod
from sewer_jax.config import (
    Config,
    Section,
    StitchConfig,
    UnrollConfig,
    config_to_dict,
    dump_config_yaml,
    load_config,
    option,
)
from sewer_jax.errors import ConfigError, InputError

DEFAULT_YAML = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"


def raises_config(fn: Callable[[], Any], *parts: str) -> ConfigError:
    """Call ``fn``, expect a ConfigError whose text contains every one of ``parts``."""
    with pytest.raises(ConfigError) as info:
        fn()
    text = str(info.value)
    for part in parts:
        assert part in text, f"{part!r} not in {text!r}"
    return info.value


def yaml_file(tmp_path: Path, text: str, name: str = "run.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ---------------------------------------------------------------------- defaults and types
def test_defaults():
    cfg = Config()
    assert cfg.unroll == UnrollConfig(cols=1200, lookahead_m=0.05, theta0_deg=0.0,
                                      batch_frames=8, interpolation_margin_px=1.0)
    assert cfg.stitch.section_m == 25.0
    assert load_config() == cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.unroll.cols = 3  # type: ignore[misc]
    assert issubclass(ConfigError, InputError)


def test_direct_construction_is_validated_and_normalised():
    assert StitchConfig(section_m=10).section_m == 10.0
    assert isinstance(StitchConfig(section_m=10).section_m, float)
    err = raises_config(lambda: UnrollConfig(cols=0), "cols", "must be > 0, got 0")
    assert err.key == "cols"
    raises_config(lambda: UnrollConfig(batch_frames=2.0), "expected int, got float 2.0")
    raises_config(lambda: UnrollConfig(lookahead_m=-0.1), "must be >= 0")
    raises_config(lambda: UnrollConfig(theta0_deg=float("nan")), "expected float")


def test_checks_across_and_of_the_kind_of_a_value():
    raises_config(lambda: load_config(overrides=["segment.overlap_rows=600"]),
                  "segment.overlap_rows", "below chunk_rows (600)")
    load_config(overrides=["segment.overlap_rows=599"])
    # The user set the other key of the check: its source is named, not none at all.
    err = raises_config(lambda: load_config(overrides=["segment.chunk_rows=1"]),
                        "--set: segment.overlap_rows", "below chunk_rows (1)")
    assert err.file == "--set"
    for key in ("report.opening_px", "report.closing_px"):  # an even square shifts the objects
        raises_config(lambda: load_config(overrides=[f"{key}=4"]), key, "must be odd")
        assert getattr(load_config(overrides=[f"{key}=5"]).report, key.split(".")[1]) == 5


def test_min_inliers_is_at_least_a_ransac_subset():
    """A pair's fit from fewer matches than RANSAC samples would count as solved with its 10
    unknowns unpinned; the bound is the pair solver's own subset size."""
    from sewer_jax.tracking.pair import PairConfig
    size = PairConfig().sample_size
    raises_config(lambda: load_config(overrides=[f"tracking.min_inliers={size - 1}"]),
                  "tracking.min_inliers", f"must be >= {size}")
    assert load_config(overrides=[f"tracking.min_inliers={size}"]).tracking.min_inliers == size
    # A pair holds at most max_matches matches: fewer slots than min_inliers, every pair weak.
    raises_config(lambda: load_config(overrides=["tracking.max_matches=11"]),
                  "tracking.max_matches", "at least min_inliers (12)")
    assert load_config(overrides=["tracking.max_matches=12"]).tracking.max_matches == 12


# ---------------------------------------------------------------------- loading
def test_a_section_or_key_given_twice_is_refused(tmp_path):
    """YAML keeps the last of two equal keys: the first section's settings were lost."""
    twice = yaml_file(tmp_path, "unroll:\n  cols: 600\nunroll:\n  lookahead_m: 0.1\n")
    raises_config(lambda: load_config(twice), str(twice), "line 3, column 1",
                  "'unroll' is given twice")
    key = yaml_file(tmp_path, "unroll:\n  cols: 600\n  cols: 900\n", "key.yaml")
    raises_config(lambda: load_config(key), "line 3, column 3", "'cols' is given twice")
    assert load_config(yaml_file(tmp_path, "unroll:\n  cols: 600\nstitch: {seam: false}\n",
                                 "fine.yaml")).unroll.cols == 600
    merged = yaml_file(tmp_path, "unroll:\n  <<: {cols: 600}\n  theta0_deg: 2\n", "merge.yaml")
    assert load_config(merged).unroll.cols == 600  # YAML merge keys still merge
    raises_config(lambda: load_config(yaml_file(tmp_path, "unroll:\n  ? [a, b]\n  : 1\n",
                                                "list.yaml")), "unhashable")


def test_yaml_file_partial_and_overrides(tmp_path):
    path = yaml_file(tmp_path, "unroll:\n  cols: 600\n  lookahead_m: 0.1\n")
    cfg = load_config(path)
    assert (cfg.unroll.cols, cfg.unroll.lookahead_m) == (600, 0.1)
    assert cfg.unroll.batch_frames == 8 and cfg.stitch == StitchConfig()  # omitted: defaults
    cfg = load_config(str(path), ["unroll.cols=300", "stitch.section_m=10",
                                  "unroll.theta0_deg=1e1"])
    assert cfg.unroll.cols == 300 and cfg.unroll.lookahead_m == 0.1  # override wins
    assert cfg.stitch.section_m == 10.0 and isinstance(cfg.stitch.section_m, float)
    assert cfg.unroll.theta0_deg == 10.0  # 1e1 is a number, not YAML 1.1's string
    assert load_config(overrides=["unroll.lookahead_m = 2.5e-2"]).unroll.lookahead_m == 0.025


@pytest.mark.parametrize("text", ["", "# only a comment\n", "unroll:\n", "stitch: {}\n"])
def test_empty_file_and_sections(tmp_path, text):
    assert load_config(yaml_file(tmp_path, text)) == Config()


@pytest.mark.parametrize("text, key, message", [
    # Not the whole list of sections: it grows with every stage.
    ("unrol:\n  cols: 3\n", "unrol", "unknown section 'unrol'; known: "),
    ("unrol:\n  cols: 3\n", "unrol", "unroll (did you mean 'unroll'?)"),
    ("unroll:\n  colz: 3\n", "unroll.colz", "unknown key in section 'unroll': 'colz'"),
    ("unroll:\n  colz: 3\n", "unroll.colz", "did you mean 'cols'?"),
    ("unroll:\n  cols: abc\n", "unroll.cols", "expected int, got str 'abc'"),
    ("unroll:\n  cols: true\n", "unroll.cols", "expected int, got bool True"),
    ("unroll:\n  cols: 12.5\n", "unroll.cols", "expected int, got float 12.5"),
    ("unroll:\n  cols: 0\n", "unroll.cols", "must be > 0"),
    ("unroll:\n  lookahead_m: [1]\n", "unroll.lookahead_m", "expected float, got list"),
    ("stitch:\n  section_m: -5\n", "stitch.section_m", "must be > 0, got -5.0"),
    ("stitch:\n  section_m: .nan\n", "stitch.section_m", "expected float"),
    ("unroll: 5\n", "unroll", "expected a mapping of keys, got int 5"),
    ("bogus: 5\n", "bogus", "unknown section 'bogus'"),
])
def test_bad_file_values(tmp_path, text, key, message):
    path = yaml_file(tmp_path, text)
    err = raises_config(lambda: load_config(path), f"{path}: {key}: ", message)
    assert (err.file, err.key) == (str(path), key)


def test_file_level_errors(tmp_path):
    raises_config(lambda: load_config(tmp_path / "none.yaml"), "none.yaml", "not found")
    path = yaml_file(tmp_path, "unroll:\n  cols: 600\n  lookahead_m: [0.1\n")
    raises_config(lambda: load_config(path), str(path), "invalid YAML at line 4")
    path = yaml_file(tmp_path, "unroll:\n  cols: 600\n bad: 1\n")
    raises_config(lambda: load_config(path), str(path), "invalid YAML at line 3")
    path = yaml_file(tmp_path, "- 1\n- 2\n")
    raises_config(lambda: load_config(path), str(path), "mapping", "list")
    raises_config(lambda: load_config(tmp_path), str(tmp_path), "cannot read")


@pytest.mark.parametrize("override, key, message", [
    ("unroll.cols=abc", "unroll.cols", "unroll.cols: expected int, got str 'abc'"),
    ("unroll.cols=", "unroll.cols", "expected int, got NoneType None"),
    ("unroll.cols=true", "unroll.cols", "expected int, got bool True"),
    ("unroll.cols=[1, ", "unroll.cols", "invalid YAML"),
    ("unrol.cols=3", "unrol", "did you mean 'unroll'?"),
    ("unroll.kols=3", "unroll.kols", "did you mean 'cols'?"),
    ("unroll.cols", None, "expected section.key=value, got 'unroll.cols'"),
    ("cols=3", None, "expected section.key=value"),
    (".cols=3", None, "expected section.key=value"),
    ("unroll.=3", None, "expected section.key=value"),
])
def test_bad_overrides(override, key, message):
    err = raises_config(lambda: load_config(overrides=[override]), "--set: ", message)
    assert (err.file, err.key) == ("--set", key)


def test_error_names_the_source_of_the_bad_value(tmp_path):
    path = yaml_file(tmp_path, "unroll:\n  cols: 0\nstitch:\n  section_m: 0\n")
    cfg = load_config(path, ["unroll.cols=5", "stitch.section_m=1"])  # overrides fix both
    assert (cfg.unroll.cols, cfg.stitch.section_m) == (5, 1.0)
    err = raises_config(lambda: load_config(path, ["unroll.cols=-1"]), "unroll.cols")
    assert err.file == "--set"
    err = raises_config(lambda: load_config(path, ["unroll.cols=5"]), "stitch.section_m")
    assert err.file == str(path)


# ---------------------------------------------------------------------- generic typing
@dataclasses.dataclass(frozen=True)
class DemoConfig(Section):
    """A section with every supported field type."""

    mode: Literal["fast", "exact"] = option("fast", "how hard to try")
    size: tuple[int, int] = option((2, 3), "rows and columns", gt=0)
    scales: tuple[float, ...] = option((1.0,), "pyramid scales", gt=0, le=1)
    name: str | None = option(None, "an optional label")
    limit: float | None = option(None, "an optional bound", ge=0)
    flag: bool = option(False, "a switch")


@dataclasses.dataclass(frozen=True)
class DemoRoot:
    unroll: UnrollConfig = dataclasses.field(default_factory=UnrollConfig)
    demo: DemoConfig = dataclasses.field(default_factory=DemoConfig)


def test_generic_types_normalise():
    cfg = DemoConfig(size=[4, 5], scales=[1, 0.5], name="x", limit=3, flag=True)
    assert cfg == DemoConfig(size=(4, 5), scales=(1.0, 0.5), name="x", limit=3.0, flag=True)
    assert isinstance(cfg.scales[0], float) and isinstance(cfg.limit, float)
    assert DemoConfig(scales=[]).scales == ()


@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "slow"}, "mode: expected one of 'fast', 'exact', got str 'slow'"),
    ({"size": [1, 2, 3]}, "size: expected a list of 2 (int, int)"),
    ({"size": [1, "2"]}, "size: expected a list of 2 (int, int)"),
    ({"size": (0, 2)}, "size: must be > 0, got (0, 2)"),
    ({"scales": [0.5, 2]}, "scales: must be <= 1"),
    ({"scales": 0.5}, "scales: expected a list of float"),
    ({"name": 3}, "name: expected str or null, got int 3"),
    ({"limit": -1}, "limit: must be >= 0"),
    ({"flag": 1}, "flag: expected bool, got int 1"),
    ({"flag": "yes"}, "flag: expected bool"),
])
def test_generic_type_errors(kwargs, message):
    raises_config(lambda: DemoConfig(**kwargs), message)


def test_adding_a_section_needs_no_loader_code(tmp_path, monkeypatch):
    monkeypatch.setattr(config_mod, "Config", DemoRoot)
    path = yaml_file(tmp_path, "demo:\n  mode: exact\n  size: [7, 8]\n  flag: yes\n")
    cfg = load_config(path, ["demo.name=pipe 3", "demo.scales=[1, 0.25]"])
    assert isinstance(cfg, DemoRoot)
    assert cfg.demo == DemoConfig(mode="exact", size=(7, 8), scales=(1.0, 0.25), name="pipe 3",
                                  flag=True)
    raises_config(lambda: load_config(overrides=["demo.mode=slow"]), "--set: demo.mode: ")
    raises_config(lambda: load_config(overrides=["stitch.section_m=1"]),
                  "known: demo, unroll")
    text = dump_config_yaml(cfg)
    assert "  # pyramid scales\n  scales: [1.0, 0.25]\n" in text
    assert load_config(yaml_file(tmp_path, text, "dumped.yaml")) == cfg
    assert config_to_dict(cfg)["demo"]["size"] == [7, 8]


# ---------------------------------------------------------------------- recording a run
def test_config_to_dict_and_dump_round_trip(tmp_path):
    cfg = load_config(overrides=["unroll.cols=640", "unroll.theta0_deg=-7.5",
                                 "stitch.section_m=0.001"])
    as_dict = config_to_dict(cfg)
    assert as_dict["unroll"]["cols"] == 640 and as_dict["stitch"]["section_m"] == 0.001
    assert json.loads(json.dumps(as_dict)) == as_dict
    for comments in (True, False):
        text = dump_config_yaml(cfg, comments=comments)
        assert yaml.safe_load(text) == as_dict
        assert load_config(yaml_file(tmp_path, text, f"c{comments}.yaml")) == cfg
        assert ("#" in text) == comments


# ---------------------------------------------------------------------- configs/default.yaml
def test_default_yaml_is_the_defaults():
    assert load_config(DEFAULT_YAML) == Config()


def test_default_yaml_documents_every_option():
    """Every section and key is in the file, each key with a comment line above it."""
    text = DEFAULT_YAML.read_text()
    parsed = yaml.safe_load(text)
    defaults = Config()
    expected = {f.name: {g.name for g in dataclasses.fields(getattr(defaults, f.name))}
                for f in dataclasses.fields(Config)}
    assert {section: set(keys) for section, keys in parsed.items()} == expected
    lines = text.splitlines()
    for section, keys in expected.items():
        for key in keys:
            (index,) = [i for i, line in enumerate(lines) if re.match(rf"\s+{key}:", line)]
            comment = lines[index - 1].strip()
            assert comment.startswith("#") and len(comment) > 10, f"{section}.{key} undocumented"


def test_every_shipped_config_loads():
    """The training configs the README and RESULTS name are valid configs (keys, types)."""
    names = sorted(p.name for p in DEFAULT_YAML.parent.glob("*.yaml"))
    assert "train_synthetic.yaml" in names and len(names) >= 3
    for name in names:
        cfg = load_config(DEFAULT_YAML.parent / name)
        if name.startswith("train_"):
            assert cfg.train.dataset and cfg.train.steps > 0, name
