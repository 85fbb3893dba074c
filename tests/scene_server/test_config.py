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
        # Found by review: these started, then failed every request (500) or the bind.
        ({"worlds_dir": "w", "limits": {"max_body_bytes": "big"}},
         r"\[limits\] max_body_bytes = 'big' is not a whole number"),
        ({"worlds_dir": "w", "limits": {"requests_per_second": "fast"}},
         r"\[limits\] requests_per_second = 'fast' is not a number"),
        ({"worlds_dir": "w", "limits": {"request_burst": float("nan")}}, "must be above 0"),
        ({"worlds_dir": "w", "limits": {"max_connections_per_peer": 0}}, "must be above 0"),
        ({"worlds_dir": "w", "limits": 5}, "is not a \\[limits\\] table"),
        ({"worlds_dir": "w", "port": "abc"}, "port = 'abc' is not a whole number"),
        ({"worlds_dir": "w", "sap": 1}, "sap = 1 is not true or false"),
        ({"worlds_dir": "w", "compact_every": 0}, "compact_every = 0 must be 1 or more"),
        # And these were a bare traceback.
        ({"worlds_dir": "w", "tokens": "abc"}, "tokens = 'abc' is not a list of"),
        ({"worlds_dir": "w", "tokens": ["abc"]}, "is not a list of"),
        ({"worlds_dir": "w", "mcast_ttl": 300}, r"mcast_ttl = 300 is outside 0\.\.255"),
    ],
)  # fmt: skip
def test_bad_configuration_names_the_problem(tmp_path: Path, values, complaint):
    with pytest.raises(ConfigError, match=complaint):
        config_from_mapping(values, tmp_path)


def test_numbers_may_be_written_as_integers(tmp_path: Path):
    config = config_from_mapping(
        {"worlds_dir": "w", "mcast_quarantine": 5, "limits": {"requests_per_second": 5}}, tmp_path
    )
    assert config.mcast_quarantine == 5 and config.limits.requests_per_second == 5
