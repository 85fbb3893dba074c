"""TOML configuration standing in for the flags."""

from pathlib import Path

import pytest

from scene_server.config import ConfigError, config_from_mapping


def test_a_token_may_name_one_world_or_several(tmp_path: Path):
    config = config_from_mapping(
        {"worlds_dir": "w", "listen": "127.0.0.1:9000",
         "tokens": [{"token": "a", "role": "owner", "worlds": "gallery"},
                    {"token": "b", "role": "editor", "worlds": ["gallery", "mall"]},
                    {"token": "c", "role": "visitor"}]},
        tmp_path,
    )  # fmt: skip
    assert config.worlds_dir == (tmp_path / "w").resolve() and config.port == 9000
    assert [config.role("a", w) for w in ("gallery", "g", "mall")] == ["owner", None, None]
    assert [config.role("b", w) for w in ("gallery", "g", "mall")] == ["editor", None, "editor"]
    assert config.role("c", "anything") == "visitor" and config.role("d", "gallery") is None


@pytest.mark.parametrize(
    ("values", "complaint"),
    [
        ({"worlds_dir": "w", "colour": "red"}, "unknown configuration keys"),
        ({"listen": "x:1"}, "worlds_dir is required"),
        ({"worlds_dir": "w", "network": "10.0.0.0/8"}, "not inside 224.0.0.0/4"),
        ({"worlds_dir": "w", "tokens": [{"token": "t", "role": "admin"}]}, "not one of"),
        ({"worlds_dir": "w", "limits": {"max_bodies": 3}}, r"\[limits\]"),
        ({"worlds_dir": "w", "listen": "nowhere"}, "is not HOST:PORT"),
    ],
)
def test_bad_configuration_names_the_problem(tmp_path: Path, values, complaint):
    with pytest.raises(ConfigError, match=complaint):
        config_from_mapping(values, tmp_path)
