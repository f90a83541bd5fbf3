"""Config files: the default loads; each kind of mistake gets ONE message naming file, line, key."""

from pathlib import Path

import pytest

from fitngp.config import DEFAULT_CONFIG, load_config, with_overrides
from fitngp.options import ConfigError


def write(tmp_path: Path, text: str, name: str = "cell.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_default_config_loads():
    cfg = load_config(DEFAULT_CONFIG)
    assert cfg.arm.driver == "sim"
    assert sum(cfg.scan.views_per_ring) == 78


def test_every_shipped_config_loads():
    for p in sorted((DEFAULT_CONFIG.parent).glob("*.yaml")):
        load_config(p)


@pytest.mark.parametrize(
    "text, line, key, words",
    [
        ("scan:\n  radius: 0.3\n  radiuss: 0.4\n", 3, "scan.radiuss", "unknown key"),
        ("scan:\n  radius: fast\n", 2, "scan.radius", "expected a number"),
        ("scan:\n  radius: 7.5\n", 2, "scan.radius", "out of range"),
        ("arm:\n  driver: kuka\n", 2, "arm.driver", "allowed"),
        ("scnn:\n  radius: 0.3\n", 1, "scnn", "unknown section"),
        ("scan:\n  radius: [0.3\n", None, "(syntax)", "not valid YAML"),
        ("scan:\n  views_per_ring: [1, 2]\n", 2, "scan.views_per_ring", "one entry per elevation"),
        ("camera:\n  width: 640.5\n", 2, "camera.width", "integer"),
        ("arm:\n  home: [0, 1, 2]\n", 2, "arm.home", "exactly 6"),
        ("board:\n  marker_m: 0.05\n", 2, "board.marker_m", "smaller than the square"),
    ],
)
def test_bad_config_one_clear_message(tmp_path, text, line, key, words):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    err = e.value
    assert err.file == str(p)
    assert err.key == key
    assert words in err.reason
    if line is not None:
        assert err.line == line
        assert f"{p}:{line}: {key}:" in str(err)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.yaml")


def test_extends_overrides_key_by_key(tmp_path):
    write(tmp_path, "scan:\n  radius: 0.35\n  settle_s: 0.3\n", "base.yaml")
    p = write(tmp_path, "extends: base.yaml\nscan:\n  radius: 0.4\n")
    cfg = load_config(p)
    assert cfg.scan.radius == 0.4 and cfg.scan.settle_s == 0.3


def test_error_in_extended_file_points_at_it(tmp_path):
    base = write(tmp_path, "scan:\n  radius: -1\n", "base.yaml")
    p = write(tmp_path, "extends: base.yaml\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.file == str(base) and e.value.line == 2


def test_with_overrides_validates():
    cfg = load_config()
    assert with_overrides(cfg, scan={"radius": 0.25}).scan.radius == 0.25
    with pytest.raises(ConfigError):
        with_overrides(cfg, scan={"radius": -1.0})


def test_a_payload_lighter_than_the_gripper_is_refused_where_it_was_set(tmp_path):
    """setPayload overrides the pendant: 0.35 kg with a 2F-85 (0.925 kg) would mean protective stops."""
    ur_oak = DEFAULT_CONFIG.parent / "ur_oak.yaml"
    assert load_config(ur_oak).arm.payload_kg >= 0.925  # the shipped real cell
    p = write(tmp_path, f"extends: {ur_oak}\narm:\n  payload_kg: 0.35\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert (e.value.file, e.value.line, e.value.key) == (str(p), 3, "arm.payload_kg")
    assert "2f85" in e.value.reason and "0.925" in e.value.reason and "payload_cog" in e.value.reason
    q = write(tmp_path, f"extends: {ur_oak}\narm:\n  payload_kg: 0.35\ngripper:\n  driver: none\n", "nogrip.yaml")
    assert load_config(q).arm.payload_kg == 0.35  # a camera alone may weigh that


@pytest.mark.parametrize("text, key", [
    ("gripper:\n  driver: robotiq_urcap\n", "gripper.urcap_host"),
    ("gripper:\n  keepalive_s: 1.5\n", "gripper.keepalive_s"),
])
def test_gripper_transport_settings_are_checked(tmp_path, text, key):
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, text))
    assert e.value.key == key
